"""Throughput of the synthetic renderer, single thread: images/s per core at 64 px and 96 px.

    python -m benchmarks.synthetic_render [--n 300]

Prints one line per size and a JSON summary (render only; PNG encoding timed separately).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import cv2
import numpy as np

from hpe_jax.synthetic import head as head_model
from hpe_jax.synthetic.recordings import rng_for
from hpe_jax.synthetic.render import dataset_camera, render, sample_scene
from hpe_jax.synthetic.world import sample_pose


def images_per_second(size: int, n: int) -> float:
    cam = dataset_camera(size)
    jobs = []
    for i in range(n):  # sample outside the timed loop: measure rendering
        rng = rng_for("bench", size, i)
        jobs.append(
            (
                head_model.sample_identity(rng),
                head_model.sample_expression(rng),
                sample_pose(rng),
                sample_scene(rng, size),
            )
        )
    render(*jobs[0][:3], jobs[0][3], cam)  # warm the ray cache
    t = time.perf_counter()
    for ident, expr, pose, scene in jobs:
        render(ident, expr, pose, scene, cam)
    return n / (time.perf_counter() - t)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=300)
    args = p.parse_args(argv)
    cv2.setNumThreads(1)  # per core
    out = {"threads": 1, "cpu_count": os.cpu_count(), "n": args.n}
    for size in (64, 96):
        ips = images_per_second(size, args.n)
        out[f"images_per_s_{size}px"] = round(ips, 1)
        print(f"{size}x{size}: {ips:.0f} images/s per core")
    img = np.random.default_rng(0).integers(0, 255, (96, 96, 3), np.uint8)
    t = time.perf_counter()
    for _ in range(200):
        cv2.imencode(".png", img)
    out["png_encode_ms_96px"] = round((time.perf_counter() - t) / 200 * 1e3, 3)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
