"""Experiment grid runner: a sweep is a base preset plus named overrides, one per cell.

Layout of a sweep's results::

    <workdir>/<sweep>/
      plan.json                       the resolved plan (cells, datasets)
      teacher/                        shared stage 1 (sweeps that use a teacher): checkpoints, model, metrics.json
      teacher_store/                  shared teacher-latent store
      <cell>/[seed_<k>/]              checkpoints/, model/, metrics.jsonl, cell.json, metrics.json
      tables/                         <table>.md / .tex / .csv (see experiments.tables)

Every ``metrics.json`` holds the per-set MAE (yaw, pitch, roll, mean, kept/dropped counts), the paper's
combined averages, wall time, the full resolved config and its hash, seed, package versions, the git
commit and the device. A cell is *done* when its ``metrics.json`` carries the hash of the config it
would run now (including the teacher's fingerprint); a cell whose config changed is wiped and rerun;
an interrupted cell resumes from its last checkpoint (orbax saves are atomic), so killing the sweep
at any moment loses at most the work since the last checkpoint.

Several machines: give each job one cell with ``--only CELL`` (same ``--workdir`` on a shared disk);
the shared teacher stage is built by whichever job gets there first (run the teacher first, e.g.
``--only teacher``, to avoid duplicate work). Several devices on one machine are used data-parallel
by every cell; several hosts of one job: ``--distributed`` calls ``jax.distributed.initialize()``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from hpe_jax.configs import PRESETS, Config, add_config_arguments, parse_overrides, require_init
from hpe_jax.data.datasets import DatasetRef, builder_module, open_source
from hpe_jax.data.errors import DataError
from hpe_jax.evaluate import check_export
from hpe_jax.fsutil import write_json_atomic
from hpe_jax.paths import default_workdir, source_checkout
from hpe_jax.results import combined_rows, severity_levels

TEACHER = "teacher"


@dataclasses.dataclass(frozen=True)
class Cell:
    """One row of a sweep: ``overrides`` on the base config; ``student`` cells start from the teacher."""

    name: str
    label: str
    overrides: dict
    student: bool = False


@dataclasses.dataclass(frozen=True)
class Sweep:
    name: str
    description: str
    cells: tuple[Cell, ...]
    param: str  # the swept config field, for tables and curves ("alpha", "beta", ...)
    uses_teacher: bool = False
    teacher_row: bool = False  # show the teacher as a row of the table (the paper's "Hopenet")
    base_overrides: dict = dataclasses.field(default_factory=dict)  # per-preset tweaks of this sweep
    eval_sets: Callable[[Config], tuple[str, ...]] | None = None  # evaluation sets other than the preset's
    tables: tuple[str, ...] = ("pairs",)  # which table builders apply (see experiments.tables)


@dataclasses.dataclass
class CellResult:
    name: str
    seed: int
    metrics: dict
    skipped: bool


# ---------------------------------------------------------------------------------------------------
# Provenance.


def package_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "tensorflow-datasets", "numpy",
                "opencv-python-headless"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def git_commit() -> str | None:
    """The commit of the source checkout hpe_jax runs from (``-dirty`` if modified); None when installed."""
    root = source_checkout()
    if root is None:
        return None
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
        if sha.returncode != 0:
            return None
        return sha.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def device_info() -> dict:
    import jax

    d = jax.devices()
    return {"backend": jax.default_backend(), "count": len(d), "kind": d[0].device_kind,
            "processes": jax.process_count(), "host": platform.node(), "cpu_count": os.cpu_count()}


def config_hash(cfg: Config, extra: str = "") -> str:
    return hashlib.sha256((cfg.to_json() + extra).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------------
# Planning.


@dataclasses.dataclass
class PlannedCell:
    cell: Cell
    seed: int
    config: Config  # resolved, except the teacher paths filled in at run time
    directory: Path


def sweep_root(sweep: Sweep, workdir) -> Path:
    return Path(workdir) / sweep.name


def base_config(sweep: Sweep, preset: str, overrides: dict) -> Config:
    cfg = PRESETS[preset].replace(**sweep.base_overrides.get(preset, {}))  # validated with the overrides
    if sweep.eval_sets is not None:
        cfg = cfg.replace(eval_sets=sweep.eval_sets(cfg))
    cfg = require_init(cfg.replace(**overrides).validate(), needs_teacher=sweep.uses_teacher)
    for path in (cfg.init_checkpoint, cfg.teacher_checkpoint):
        if path:
            check_export(path)  # a typo fails here, before any data is touched
    return cfg


def plan(sweep: Sweep, preset: str, workdir, *, seeds: Sequence[int] = (0,), only: Sequence[str] | None = None,
         overrides: dict | None = None) -> tuple[Config, list[PlannedCell]]:
    base = base_config(sweep, preset, overrides or {})
    root = sweep_root(sweep, workdir)
    names = [c.name for c in sweep.cells]
    if only:
        unknown = sorted(set(only) - set(names) - {TEACHER})
        if unknown:
            raise ValueError(f"--only: unknown cell(s) {unknown}; {sweep.name} has {names}")
    cells = []
    for cell in sweep.cells:
        if only and cell.name not in only:
            continue
        for seed in seeds:
            cfg = base.replace(seed=seed, **cell.overrides).validate()
            d = root / cell.name / (f"seed_{seed}" if len(seeds) > 1 else "")
            cells.append(PlannedCell(cell, seed, cfg, d))
    return base, cells


COMPILE_OVERHEAD_S = 15.0  # jit of the train and eval steps, per cell


# Published sizes of the manually downloaded datasets, for a plan before they are built: 300W-LP
# (per config), AFLW2000-3D, BIWI (all frames; sequences 01-05).
PUBLISHED_SIZES = {("the300w_lp_occluded", "train"): 61225, ("aflw2000_3d", "test"): 2000,
                   ("biwi_kinect", "test"): 15678, ("biwi_kinect", "test_01_05"): 3430}


def dataset_sizes(specs: Sequence[str], cfg: Config) -> dict[str, int | None]:
    """Example counts from built datasets' metadata, the builder's declared sizes or the published
    sizes (:data:`PUBLISHED_SIZES`), without building anything."""
    from hpe_jax.paths import default_data_dir

    out = {}
    for spec in specs:
        ref = DatasetRef.parse(spec)
        n = None
        try:
            mod = builder_module(ref.builder)
            b = mod.Builder(data_dir=str(cfg.data_dir or default_data_dir()), config=ref.config)
            split = b.info.splits.get(ref.split) if b.info.splits else None
            if split is not None and split.num_examples:
                n = int(split.num_examples)
            else:
                sizes = getattr(b.builder_config, "sizes", None) or getattr(mod.Builder, "SPLIT_SIZES", {})
                n = sizes.get(ref.split)
        except Exception:  # a real dataset that is not there: its published size, if any
            n = None
        n = n if n is not None else PUBLISHED_SIZES.get((ref.builder, ref.split))
        cap = cfg.max_eval_examples if spec in cfg.eval_sets else cfg.max_train_examples
        out[spec] = min(n, cap) if (n is not None and cap) else n
    return out


def describe_plan(sweep: Sweep, preset: str, base: Config, cells: list[PlannedCell], root: Path) -> str:
    sizes = dataset_sizes([*base.train_sets, base.clean_train_set, *base.eval_sets], base)
    import jax

    # Rough throughput for the estimate: measured figures of the default model on this project's machines.
    img_s = {"cpu": {18: 90.0, 34: 45.0, 50: 3.0}, "gpu": {18: 4000.0, 34: 2500.0, 50: 1500.0}}
    backend = "cpu" if jax.default_backend() == "cpu" else "gpu"
    rates = {k: v.get(base.depth, 50.0) * (64 / base.image_size) ** 2 for k, v in img_s.items()}
    rate = rates[backend]
    n_train = sum(sizes.get(s) or 0 for s in base.train_sets)
    n_clean = sizes.get(base.clean_train_set) or 0
    n_eval = sum(sizes.get(s) or 0 for s in base.eval_sets)
    lines = [f"sweep {sweep.name} (preset {preset}): {sweep.description}", f"  results: {root}"]
    lines.append("  datasets:")
    for s, n in sizes.items():
        ref = DatasetRef.parse(s)
        published = n is not None and n == PUBLISHED_SIZES.get((ref.builder, ref.split))
        lines.append(f"    {s}: {n if n is not None else 'not available (manual download)'} examples"
                     + (" (published size, not built yet)" if published else ""))
    stages = []  # (training images, evaluated images) per stage; the seconds follow from a rate
    if sweep.uses_teacher:
        if base.teacher_checkpoint:  # evaluation and the store only
            stages.append((0, n_eval + n_clean))
            lines.append(f"  stage teacher: {base.teacher_checkpoint} evaluated as it is (no training), then the teacher store")
        else:
            images = min((base.max_steps or 10**12) * base.batch_size, base.epochs * n_clean)
            stages.append((images, n_eval + n_clean))
            lines.append(f"  stage teacher: ResNet-{base.depth} on {base.clean_train_set}, {base.epochs} epochs, "
                         f"{images:,} training images, then the teacher store")

    def seconds(images: int, evaluated: int, r: float) -> float:
        return COMPILE_OVERHEAD_S + images / r + evaluated / (4 * r)

    lines.append(f"  train sets: {', '.join(base.train_sets)} ({n_train} examples)")
    for pc in cells:
        epochs = (pc.config.student_epochs or pc.config.epochs) if pc.cell.student else pc.config.epochs
        images = min((pc.config.max_steps or 10**12) * pc.config.batch_size, epochs * n_train)
        stages.append((images, n_eval))
        diff = ", ".join(f"{k}={v}" for k, v in pc.cell.overrides.items())
        lines.append(f"  cell {pc.cell.name} (seed {pc.seed}): {diff}{' [from teacher]' if pc.cell.student else ''}, "
                     f"{epochs} epochs, {images:,} training images (~{seconds(images, n_eval, rate):.0f} s on {backend})")
    lines.append(f"  eval sets: {', '.join(base.eval_sets)}")
    if not n_train:
        lines.append("  estimated time: unknown until the training set is built (see the README's GPU-hour estimate)")
        return "\n".join(lines)
    total = {k: sum(seconds(i, e, r) for i, e in stages) for k, r in rates.items()}
    lines.append(f"  estimated time: ~{total[backend] / 60:.1f} min on {backend} (rough: {rate:.1f} img/s assumed)")
    if backend == "cpu":  # a big sweep is planned on a CPU host and run on a GPU
        lines.append(f"  on one GPU: ~{total['gpu'] / 3600:.1f} GPU hours (rough: {rates['gpu']:.0f} img/s assumed)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------
# Running.


def _prepare_dir(directory: Path, key: str) -> None:
    """Make ``directory`` hold work for ``key``: wipe it if it holds another config's work."""
    marker = directory / "cell.json"
    if marker.exists():
        try:
            old = json.loads(marker.read_text()).get("key")
        except json.JSONDecodeError:
            old = None
        if old != key:
            shutil.rmtree(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if not marker.exists():
        write_json_atomic(marker, {"key": key})


def _done(directory: Path, key: str) -> dict | None:
    f = directory / "metrics.json"
    if f.exists():
        m = json.loads(f.read_text())
        if m.get("key") == key:
            return m
    return None


def _result_record(name: str, sweep: Sweep, cfg: Config, key: str, res, wall: float, extra: dict | None = None) -> dict:
    return {
        "cell": name, "sweep": sweep.name, "key": key, "seed": cfg.seed, "config": cfg.to_dict(),
        "eval": res.metrics, "combined": combined_rows(res.metrics), "wall_s": wall, "train_steps": res.steps,
        "angle_mode": cfg.angle_mode,
        "resumed_from": res.resumed_from, "versions": package_versions(), "git_commit": git_commit(),
        "device": device_info(), "finished_at": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        **(extra or {}),
    }


def run_stage(name: str, sweep: Sweep, cfg: Config, directory: Path, key_extra: str = "", *, progress: bool = True,
              extra: dict | None = None, train_fn=None) -> tuple[dict, bool]:
    """Train + evaluate one config in ``directory`` unless already done; returns (metrics record, skipped).
    ``train_fn(cfg, directory, progress=) -> FitResult`` replaces training (a pretrained teacher's row)."""
    from hpe_jax.train import resolve_angle_mode, run

    cfg = resolve_angle_mode(cfg)  # the mode used is part of the key and of metrics.json
    key = config_hash(cfg, key_extra)
    done = _done(directory, key)
    if done is not None:
        return done, True
    _prepare_dir(directory, key)
    t0 = time.time()
    res = (train_fn or run)(cfg, directory, progress=progress)
    record = _result_record(name, sweep, cfg, key, res, time.time() - t0, extra)
    write_json_atomic(directory / "metrics.json", record)
    return record, False


def run_sweep(sweep: Sweep, preset: str = "default", workdir=None, *, seeds: Sequence[int] = (0,),
              only: Sequence[str] | None = None, overrides: dict | None = None, progress: bool = True,
              dry_run: bool = False, peers: Sequence[str] = (), out=print) -> list[CellResult]:
    from tqdm.auto import tqdm

    from hpe_jax import checkpoint as ckpt_lib
    from hpe_jax.lsr import ensure_store, student_config, teacher_config, teacher_export_dir, teacher_runner

    workdir = Path(workdir) if workdir else default_workdir()
    base, cells = plan(sweep, preset, workdir, seeds=seeds, only=only, overrides=overrides)
    root = sweep_root(sweep, workdir)
    if dry_run:
        out(describe_plan(sweep, preset, base, cells, root))
        return []
    root.mkdir(parents=True, exist_ok=True)
    write_json_atomic(root / "plan.json", {"sweep": sweep.name, "preset": preset, "seeds": list(seeds),
                                           "param": sweep.param, "teacher_row": sweep.teacher_row,
                                           "tables": list(sweep.tables),
                                           "cells": [{"name": c.cell.name, "label": c.cell.label, "seed": c.seed,
                                                      "dir": str(c.directory.relative_to(root)),
                                                      "value": c.cell.overrides.get(sweep.param)} for c in cells],
                                           "base": base.to_dict()})
    results: list[CellResult] = []
    teacher_export = store_dir = None
    teacher_fp = ""
    if sweep.uses_teacher and (not only or TEACHER in only or any(c.cell.student for c in cells)):
        # With teacher_checkpoint: no training, the row is that export evaluated (keyed by its fingerprint).
        teacher_export = teacher_export_dir(base, root / TEACHER)
        pretrained_fp = ckpt_lib.fingerprint(teacher_export) if base.teacher_checkpoint else ""
        rec, skipped = run_stage(TEACHER, sweep, teacher_config(base), root / TEACHER, key_extra=pretrained_fp,
                                 progress=progress, train_fn=teacher_runner(base))
        out(_summary(TEACHER, rec, skipped))
        results.append(CellResult(TEACHER, base.seed, rec, skipped))
        teacher_fp = ckpt_lib.fingerprint(teacher_export)
        store_dir = root / "teacher_store"
        if any(c.cell.student and c.config.latent_loss == "store" for c in cells):
            ensure_store(base, teacher_export, store_dir, progress=progress)
    bar = tqdm(cells, desc=f"{sweep.name} cells", unit="cell", disable=not progress, position=0)
    for pc in bar:
        cfg = pc.config
        if pc.cell.student:
            cfg = student_config(cfg, teacher_export, store_dir)
        bar.set_postfix(cell=pc.cell.name)
        rec, skipped = run_stage(pc.cell.name, sweep, cfg, pc.directory, key_extra=teacher_fp, progress=progress,
                                 extra={"label": pc.cell.label})
        results.append(CellResult(pc.cell.name, pc.seed, rec, skipped))
        (bar.write if progress else out)(_summary(pc.cell.name, rec, skipped))
    bar.close()
    if "severity" in sweep.tables:
        write_severity_levels(root, base)
    if peers:
        from experiments.peer_rows import evaluate_peers

        evaluate_peers(peers, base, root, out=out)
    from experiments.tables import write_tables

    text = write_tables(root)
    out(text)
    return results


def write_severity_levels(root: Path, cfg: Config) -> None:
    """Mean fraction of face pixels covered per spoon-level evaluation set (the paper's Fig. 7 figures)."""
    import numpy as np

    cover = {}
    for _, spec in severity_levels(cfg.eval_sets):
        src = open_source(spec, cfg.data_dir, max_examples=cfg.max_eval_examples)
        cover[spec] = float(np.mean([float(src[i]["occluded_fraction"]) for i in range(len(src))]))
    write_json_atomic(root / "severity_levels.json", cover)


def _summary(name: str, rec: dict, skipped: bool) -> str:
    parts = [f"{s.split('/')[-1]} {m['mean']:.2f}" for s, m in rec["eval"].items()]
    tag = "cached" if skipped else f"{rec['wall_s']:.0f} s"
    return f"[{tag}] {name}: avg MAE " + ", ".join(parts)


def main(sweep: Sweep, argv=None) -> int:
    """The command line of one sweep (``python -m experiments.<sweep>``, ``hpe-<sweep>``)."""
    p = argparse.ArgumentParser(prog=f"python -m experiments.{sweep.name}", description=sweep.description)
    add_config_arguments(p)
    p.add_argument("--workdir", default=None, help=f"results root (default {default_workdir()})")
    p.add_argument("--only", nargs="*", default=None, metavar="CELL", help="run only these cells (and 'teacher')")
    p.add_argument("--seed", type=int, default=0, help="seed of the (single-seed) run")
    p.add_argument("--seeds", type=int, default=1, help="number of seeds per cell (seed, seed+1, ...); tables show mean ± std")
    p.add_argument("--dry-run", action="store_true", help="print the plan (cells, datasets, estimated time) and exit")
    p.add_argument("--peers", nargs="*", default=[], help="peer models to add as table rows (e.g. fsanet)")
    p.add_argument("--distributed", action="store_true", help="jax.distributed.initialize() first (multi-host)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.distributed:
        import jax

        jax.distributed.initialize()
    from hpe_jax.train import enable_compilation_cache

    enable_compilation_cache()
    seeds = list(range(args.seed, args.seed + args.seeds))
    from hpe_jax.train import NonFiniteLossError

    try:
        run_sweep(sweep, args.preset, args.workdir, seeds=seeds, only=args.only, overrides=parse_overrides(args.set),
                  progress=not args.no_progress, dry_run=args.dry_run, peers=args.peers)
    except (DataError, NonFiniteLossError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
