"""Sweeps as cluster jobs, through submitit (FAIR's launcher): the shared stages first, then one job per
cell, then one job that evaluates the peers and writes the tables.

    python -m experiments.beta_sweep --launcher slurm --slurm-partition gpu --gpus-per-job 1 [--set ...]
    python -m experiments.beta_sweep --launcher local      # the same jobs as subprocesses of this machine

Every job is the sweep's own command line run in a fresh process (:func:`run_job`), so a job does exactly
what ``python -m experiments.<sweep> --only CELL`` does: the locks of :mod:`experiments.grid` stay the
safety net when two users or two launches overlap, a finished cell is cached, and an interrupted one
resumes from its checkpoint. Rerunning the command therefore resubmits what a killed job left unfinished
and nothing else. On SLURM the cell jobs are one array that depends on the shared job (``afterok``), and
the tables job on the array (``afterany``); the command returns once they are queued. ``local`` waits
for each step in turn (submitit's local executor has no dependencies) and prints the tables.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Sequence
from pathlib import Path

LAUNCHERS = ("slurm", "local")


@dataclasses.dataclass(frozen=True)
class LaunchJob:
    """What every job gets: the sweep module's name and the arguments that reproduce this command line
    (preset, workdir, ``--set``, seeds), and the resources of one job."""

    sweep: str
    base_args: tuple[str, ...]
    folder: Path  # submitit's pickles and logs
    partition: str | None = None
    gpus_per_job: int = 0
    cpus_per_job: int | None = None
    mem_gb: int | None = None
    timeout_min: int = 24 * 60


def run_job(sweep: str, argv: Sequence[str]) -> int:
    """One job: ``python -m experiments.<sweep> ARGV`` in this process; a non-zero status is an error
    (submitit then marks the job failed and keeps its log)."""
    rc = importlib.import_module(f"experiments.{sweep}").main(list(argv))
    if rc != 0:
        raise RuntimeError(f"experiments.{sweep} {' '.join(argv)} exited with status {rc}")
    return rc


def executor(spec: LaunchJob, kind: str):
    """A submitit executor for ``kind`` ("slurm" or "local") with the job's resources."""
    import submitit  # the cluster extra: only launches need it

    if kind == "local":
        ex = submitit.LocalExecutor(folder=str(spec.folder))
        ex.update_parameters(timeout_min=spec.timeout_min)
        return ex
    ex = submitit.AutoExecutor(folder=str(spec.folder), cluster="slurm")
    params = {"timeout_min": spec.timeout_min, "slurm_partition": spec.partition, "name": f"hpe-{spec.sweep}"}
    if spec.gpus_per_job:
        params["gpus_per_node"] = spec.gpus_per_job
    if spec.cpus_per_job:
        params["cpus_per_task"] = spec.cpus_per_job
    if spec.mem_gb:
        params["mem_gb"] = spec.mem_gb
    ex.update_parameters(**{k: v for k, v in params.items() if v is not None})
    return ex


def cell_args(cells: Sequence[tuple[str, int]]) -> list[list[str]]:
    """The ``--only CELL --seed N`` arguments of each (cell, seed) job: its cell only, no tables (a damaged
    sibling's result fails the finish job, not this one)."""
    return [["--only", name, "--seed", str(seed), "--seeds", "1", "--stages", "cells"] for name, seed in cells]


def launch(
    spec: LaunchJob, kind: str, cells: Sequence[tuple[str, int]], *, finish_args: Sequence[str] = (), out=print
) -> int:
    """Submit the shared stages, the cells and the tables job; for ``local``, wait for each and return the
    number of failed jobs (0: the tables are written)."""
    if kind not in LAUNCHERS:
        raise ValueError(f"--launcher must be one of {LAUNCHERS}, got {kind!r}")
    ex = executor(spec, kind)
    base = list(spec.base_args)
    shared = ex.submit(run_job, spec.sweep, [*base, "--stages", "shared"])
    out(f"[launch] shared stages: job {shared.job_id} (logs in {spec.folder})")
    if kind == "slurm":
        ex.update_parameters(slurm_additional_parameters={"dependency": f"afterok:{shared.job_id}"})
        array = ex.map_array(run_job, [spec.sweep] * len(cells), [[*base, *a] for a in cell_args(cells)])
        ex.update_parameters(
            slurm_additional_parameters={"dependency": "afterany:" + ":".join(j.job_id for j in array)}
        )
        tables = ex.submit(run_job, spec.sweep, [*base, "--stages", "finish", *finish_args])
        out(
            f"[launch] {len(array)} cell jobs {array[0].job_id.split('_')[0] if array else '-'} after it, "
            f"tables job {tables.job_id} after them; rerun this command to resubmit what did not finish"
        )
        return 0
    failed = wait_jobs([shared], ["the shared stages"], out)
    if failed:
        return failed
    jobs = ex.map_array(run_job, [spec.sweep] * len(cells), [[*base, *a] for a in cell_args(cells)])
    out(f"[launch] {len(jobs)} cell jobs: {', '.join(j.job_id for j in jobs)}")
    failed = wait_jobs(jobs, [f"cell {name} seed {seed}" for name, seed in cells], out)
    tables = ex.submit(run_job, spec.sweep, [*base, "--stages", "finish", *finish_args])
    failed += wait_jobs([tables], ["the tables"], out)
    return failed


def first_error(log: Path) -> str | None:
    """The first ``error:`` line a job's command printed (its own diagnosis), else its last non-empty line."""
    try:
        lines = [x.strip() for x in Path(log).read_text(errors="replace").splitlines() if x.strip()]
    except OSError:
        return None
    return next((x for x in lines if x.startswith("error:")), lines[-1] if lines else None)


def wait_jobs(jobs, labels: Sequence[str], out) -> int:
    """Wait for ``jobs``; one line per failed job naming what it ran (``labels``), its first error line and
    its log file; the number that failed."""
    failed = 0
    for job, label in zip(jobs, labels):
        try:
            job.result()
        except Exception as e:  # submitit re-raises the job's own error (FailedJobError & co)
            failed += 1
            first = str(e).strip().splitlines()
            cause = first_error(job.paths.stderr) or (first[-1] if first else type(e).__name__)
            out(f"[launch] {label} (job {job.job_id}) failed: {cause} (log: {job.paths.stderr})")
    return failed
