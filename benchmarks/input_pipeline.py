"""Input pipeline alone (``Loader``: decode, Hopenet crop, flip/blur, collate): images/s per CPU core.

    python -m benchmarks.input_pipeline [--sizes 64,224] [--threads 1,0] [--batch 32] [--batches 20]
        [--backends threads,grain,grain-processes] [--repeats 1] [--source tfds|memory] [--data-dir DIR]
        [--json PATH]

``--source tfds`` reads ``synthetic_heads/clean:train`` (built on first use); ``memory`` uses PNG
images of the same size (96 px) held in an ``ArraySource`` (no dataset needed). ``images_per_s_per_core``
= images/s / threads; with threads = cores it shows how well the loader scales.

``--backends``: the Loader's schedulers (``threads``; ``grain``: grain threads; ``grain-processes``: grain
worker processes, ``--threads`` of them). ``--repeats N`` measures every point N times, interleaved
(all points, then all again), and reports the median with the 1-minute load average at its runs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import cv2
import numpy as np

from benchmarks.common import parse_int_list, rate, report, usable_cores
from hpe_jax.builds.datasets import open_source
from hpe_jax.data.crop_spec import CropSpec
from hpe_jax.data.features import make_example
from hpe_jax.data.images import encode_png
from hpe_jax.data.pipeline import ArraySource, Loader, SubsetSource

COLUMNS = (
    "source",
    "backend",
    "size",
    "batch",
    "threads",
    "images_per_s",
    "images_per_s_per_core",
    "repeats",
    "load_1min",
)
BACKENDS = ("threads", "grain", "grain-processes")


def memory_source(n: int, side: int = 96):
    """``n`` smooth random 96-px PNG examples (as compressible as the synthetic renderings)."""
    rng = np.random.default_rng(0)
    images = [
        cv2.resize(rng.integers(0, 256, (12, 12, 3), np.uint8), (side, side), interpolation=cv2.INTER_CUBIC)
        for _ in range(n)
    ]
    angles = rng.uniform(-80, 80, (n, 3))
    box = (0.25 * side, 0.35 * side, 0.75 * side, 0.9 * side)
    return ArraySource(
        [
            make_example(id=f"ex{i:06d}", image=encode_png(img), yaw=a[0], pitch=a[1], roll=a[2], face_box=box)
            for i, (img, a) in enumerate(zip(images, angles))
        ],
        name="memory_png96",
    )


def open_bench_source(kind: str, data_dir, n: int):
    if kind == "memory":
        return memory_source(n)
    return SubsetSource(open_source("synthetic_heads/clean:train", data_dir), n)


def loader_kwargs(backend: str, threads: int) -> dict:
    if backend == "grain-processes":
        return {"backend": "grain", "num_processes": threads or usable_cores()}
    return {"backend": backend, "num_threads": threads}


def loader_seconds(source, size: int, batch: int, threads: int, batches: int, backend: str = "threads") -> float:
    """Seconds for ``batches`` batches after the first (workers up, first batch out)."""
    loader = Loader(source, batch, CropSpec(image_size=size), train=True, seed=0, **loader_kwargs(backend, threads))
    it = loader.epoch(0)
    next(it)
    t = time.perf_counter()
    for _ in range(batches):
        next(it)
    secs = time.perf_counter() - t
    it.close()
    return secs


def loader_rate(
    source, size: int, batch: int, threads: int, batches: int, backend: str, seconds: list[float], loads: list[float]
) -> dict:
    """One row: the median of the repeats' ``seconds``."""
    r = rate(batches * batch, [statistics.median(seconds)])
    n_threads = threads or usable_cores()
    return {
        "source": source.name,
        "backend": backend,
        "size": size,
        "batch": batch,
        "threads": n_threads,
        "images_per_s": r["per_s"],
        "images_per_s_per_core": round(r["per_s"] / min(n_threads, usable_cores()), 1),
        "repeats": len(seconds),
        "load_1min": round(statistics.median(loads), 2),
    }


def interleaved_rows(source, sizes, threads_list, backends, batch: int, batches: int, repeats: int) -> list[dict]:
    points = [(size, threads, backend) for size in sizes for threads in threads_list for backend in backends]
    seconds: dict = {p: [] for p in points}
    loads: dict = {p: [] for p in points}
    for _ in range(repeats):
        for p in points:
            loads[p].append(os.getloadavg()[0])
            seconds[p].append(loader_seconds(source, p[0], batch, p[1], batches, p[2]))
    return [
        loader_rate(
            source,
            size,
            batch,
            threads,
            batches,
            backend,
            seconds[(size, threads, backend)],
            loads[(size, threads, backend)],
        )
        for size, threads, backend in points
    ]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.input_pipeline", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=parse_int_list, default=[64, 224])
    p.add_argument("--threads", type=parse_int_list, default=[1, 0], help="loader threads (0: all cores)")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--batches", type=int, default=20, help="timed batches per point")
    p.add_argument(
        "--backends",
        type=lambda v: v.split(","),
        default=["threads"],
        help=f"comma-separated, of {', '.join(BACKENDS)}",
    )
    p.add_argument("--repeats", type=int, default=1, help="measure every point this often, interleaved; report medians")
    p.add_argument("--source", choices=("tfds", "memory"), default="tfds")
    p.add_argument("--data-dir", default=None)
    p.add_argument("--json", default=None)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    bad = [b for b in args.backends if b not in BACKENDS]
    if bad:
        raise SystemExit(f"error: --backends {','.join(bad)}: not one of {', '.join(BACKENDS)}")
    cv2.setNumThreads(1)  # the Loader's threads are the parallelism; OpenCV's own pool would oversubscribe
    source = open_bench_source(args.source, args.data_dir, (args.batches + 1) * args.batch)
    rows = interleaved_rows(source, args.sizes, args.threads, args.backends, args.batch, args.batches, args.repeats)
    report("input_pipeline", rows, COLUMNS, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
