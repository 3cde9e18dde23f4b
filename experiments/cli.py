"""The command line of a sweep (``python -m experiments.<sweep>``, ``hpe-<sweep>``): the arguments are
parsed here, before the runner and JAX are imported, so ``--help`` and bad arguments answer at once.
"""

from __future__ import annotations

import argparse
import sys

from experiments import reproduce as reproduce_command
from experiments.launch import LAUNCHERS
from experiments.sweep import KEEP_CHECKPOINTS, STAGES, Sweep
from hpe_jax.core.paths import default_workdir
from hpe_jax.training.config_args import add_config_arguments


def build_parser(sweep: Sweep) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m experiments.{sweep.name}", description=sweep.description)
    add_config_arguments(p)
    p.add_argument("--workdir", default=None, help=f"results root (default {default_workdir()})")
    p.add_argument("--only", nargs="*", default=None, metavar="CELL", help="run only these cells (and 'teacher')")
    p.add_argument("--seed", type=int, default=0, help="seed of the (single-seed) run")
    p.add_argument(
        "--seeds", type=int, default=1, help="number of seeds per cell (seed, seed+1, ...); tables show mean ± std"
    )
    p.add_argument("--dry-run", action="store_true", help="print the plan (cells, datasets, estimated time) and exit")
    p.add_argument("--peers", nargs="*", default=[], help="peer models to add as table rows (e.g. fsanet)")
    p.add_argument("--distributed", action="store_true", help="jax.distributed.initialize() first (multi-host)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (dataset builds included)")
    p.add_argument("--rerun", nargs="*", default=[], metavar="CELL", help="replace these finished cells (or 'teacher')")
    p.add_argument(
        "--keep-checkpoints",
        choices=KEEP_CHECKPOINTS,
        default="best",
        help="best (default): a finished stage keeps its export, logs and best checkpoint, its resume "
        "checkpoints are removed; all: keep everything",
    )
    p.add_argument(
        "--stages",
        choices=STAGES,
        default="all",
        help="shared: the shared stages only; cells: the shared stages (cached) and the cells, no tables; "
        "finish: peers and tables only (a launch's first, cell and last jobs)",
    )
    g = p.add_argument_group("cluster launch (experiments.launch, submitit)")
    g.add_argument(
        "--launcher",
        choices=LAUNCHERS,
        default=None,
        help="submit the shared stages, one job per cell and a tables job: slurm, or local subprocesses",
    )
    g.add_argument("--slurm-partition", default=None, help="SLURM partition of the jobs")
    g.add_argument("--gpus-per-job", type=int, default=0, help="GPUs per job (SLURM)")
    g.add_argument("--cpus-per-job", type=int, default=None, help="CPUs per job (SLURM)")
    g.add_argument("--mem-gb", type=int, default=None, help="memory per job in GB (SLURM)")
    g.add_argument("--timeout-min", type=int, default=24 * 60, help="time limit per job in minutes")
    return p


def reproduce(argv=None) -> int:
    """``hpe-reproduce``: :func:`experiments.reproduce.main` (it parses first, then loads the reproduction)."""
    return reproduce_command.main(argv)


def main(sweep: Sweep, argv=None) -> int:
    """Parse ``argv`` for ``sweep``, then run it (:func:`experiments.grid.run_cli`)."""
    args = build_parser(sweep).parse_args(sys.argv[1:] if argv is None else argv)
    from experiments import grid  # after parsing: the runner loads JAX (seconds), --help must not wait for it

    return grid.run_cli(sweep, args)
