"""Occluder pasting throughput (``hpe_jax.occlusion.superimpose.occlude_example``), one thread: images/s.

    python -m benchmarks.occlusion [--sizes 96,256] [--n 200] [--library DIR] [--json PATH]

Faces are the synthetic renderer's size (96 px) and a larger real-data-like size; the face box
covers the central half. The library is the default synthetic one (built and cached on first use)
unless ``--library`` names another.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from benchmarks.common import parse_int_list, rate, report
from hpe_jax.occlusion.default_library import default_library
from hpe_jax.occlusion.library import load_library
from hpe_jax.occlusion.superimpose import occlude_example

COLUMNS = ("size", "n", "library_size", "images_per_s", "ms_per_image", "mean_occluded_fraction")


def occlusion_row(library, size: int, n: int) -> dict:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (size, size, 3), np.uint8)
    box = (0.25 * size, 0.25 * size, 0.75 * size, 0.75 * size)
    occlude_example(image, box, library, "warmup", 0)
    fracs = []
    t = time.perf_counter()
    for i in range(n):
        fracs.append(occlude_example(image, box, library, f"ex{i:06d}", 1).occluded_fraction)
    r = rate(n, [time.perf_counter() - t])
    return {
        "size": size,
        "n": n,
        "library_size": len(library),
        "threads": 1,
        "images_per_s": r["per_s"],
        "ms_per_image": round(1e3 / r["per_s"], 3),
        "mean_occluded_fraction": round(float(np.mean(fracs)), 3),
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.occlusion", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=parse_int_list, default=[96, 256])
    p.add_argument("--n", type=int, default=200)
    p.add_argument("--library", default=None, help="occluder library dir (default: the synthetic default library)")
    p.add_argument("--json", default=None)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cv2.setNumThreads(1)  # per core
    library = load_library(args.library) if args.library else default_library()
    rows = [occlusion_row(library, s, args.n) for s in args.sizes]
    report("occlusion", rows, COLUMNS, args.json, extra={"library": str(library.path)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
