"""Teacher-store lookup overhead: ``TeacherStore.lookup(ids)`` per batch vs one model-only train step.

    python -m benchmarks.teacher_lookup [--count 3000] [--dim 512] [--batch 32] [--lookups 200]
        [--depth 18] [--size 64] [--json PATH]

A store of ``count`` random latents is written as ``latents.npy`` in a temporary directory and
opened memory-mapped, as :meth:`hpe_jax.training.teacher.TeacherStore.open` does; lookups draw random ids
(shuffled training order). Target: lookup < 1% of the step (``lookup_over_step``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import report
from benchmarks.train_step import jax_runner
from hpe_jax.training.teacher import TeacherStore

COLUMNS = ("count", "dim", "batch", "lookup_ms", "step_ms", "lookup_over_step")


def mmap_store(directory: Path, count: int, dim: int):
    np.save(directory / "latents.npy", np.random.default_rng(0).normal(size=(count, dim)).astype(np.float32))
    ids = [f"train/{i:06d}" for i in range(count)]
    manifest = {"count": count, "dim": dim, "dataset": {"name": "benchmark"}}
    return TeacherStore(directory, manifest, np.load(directory / "latents.npy", mmap_mode="r"), ids), ids


def lookup_ms(store, ids: list[str], batch: int, lookups: int) -> float:
    rng = np.random.default_rng(1)
    draws = [[ids[i] for i in rng.choice(len(ids), batch, replace=False)] for _ in range(lookups)]
    store.lookup(draws[0])
    t = time.perf_counter()
    for d in draws:
        store.lookup(d)
    return (time.perf_counter() - t) / lookups * 1e3


def step_ms(depth: int, size: int, batch: int, steps: int = 3) -> float:
    run, _ = jax_runner(depth, size, batch, "auto", "float32")
    run(1)
    t = time.perf_counter()
    run(steps)
    return (time.perf_counter() - t) / steps * 1e3


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.teacher_lookup", description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=3000)
    p.add_argument("--dim", type=int, default=512)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lookups", type=int, default=200)
    p.add_argument("--depth", type=int, default=18)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--steps", type=int, default=3, help="timed train steps for the reference step time")
    p.add_argument("--step-ms", type=float, default=None, help="use this step time instead of measuring one")
    p.add_argument("--json", default=None)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="teacher_bench_") as d:
        store, ids = mmap_store(Path(d), args.count, args.dim)
        lk = lookup_ms(store, ids, args.batch, args.lookups)
        del store  # release the memory map before the directory goes
    st = args.step_ms if args.step_ms else step_ms(args.depth, args.size, args.batch, args.steps)
    row = {
        "count": args.count,
        "dim": args.dim,
        "batch": args.batch,
        "lookup_ms": float(f"{lk:.4g}"),
        "step_ms": round(st, 1),
        "lookup_over_step": float(f"{lk / st:.4g}"),
        "depth": args.depth,
        "size": args.size,
        "step_measured": not args.step_ms,
    }
    report("teacher_lookup", [row], COLUMNS, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
