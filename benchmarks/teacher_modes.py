"""Cost of the two crop-consistent teacher modes: LSR train step with ``teacher_mode=store`` (latents
looked up from the memory-mapped store and fed to the step) vs ``online`` (the frozen teacher runs on the
clean twin with the same crop inside the step), next to the plain pose-only step (beta = 0).

    python -m benchmarks.teacher_modes [--depth 18] [--size 48] [--batch 32] [--steps 4] [--json PATH]

Model-only: one fixed batch on the device; the store lookup itself is measured by
``benchmarks.teacher_lookup`` (microseconds).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import jax
import numpy as np

from benchmarks.common import bench_config, block, rate, report, time_windows
from hpe_jax.nn import checkpoint as ckpt_lib
from hpe_jax.training.trainer import Trainer, model_meta

COLUMNS = ("mode", "depth", "size", "batch", "images_per_s", "ms_per_step", "over_pose_only")


def _export(cfg, directory: Path) -> Path:
    tr = Trainer(cfg.replace(beta=0.0))
    st = tr.init_state()
    return ckpt_lib.export_model(
        directory / "teacher", jax.device_get(st.params), jax.device_get(st.batch_stats), model_meta(cfg, tr.model(st))
    )


def mode_row(mode: str, cfg, export: Path, steps: int, windows: int) -> dict:
    beta = 0.0 if mode == "pose_only" else 0.999
    c = cfg.replace(beta=beta, teacher_mode="online" if mode == "online" else "store", init_checkpoint=str(export))
    tr = Trainer(c)
    rng = np.random.default_rng(0)
    b, s = c.batch_size, c.image_size
    batch = {
        "image": rng.integers(0, 255, (b, s, s, 3), np.uint8),
        "angles": rng.uniform(-60, 60, (b, 3)).astype(np.float32),
        "valid": np.ones(b, bool),
        "clean_image": rng.integers(0, 255, (b, s, s, 3), np.uint8),
        "teacher_latent": rng.normal(size=(b, tr.latent_dim)).astype(np.float32),
    }
    dev = tr.shard_batch(batch)
    state = {"s": tr.init_state()}

    def window():
        for _ in range(steps):
            state["s"], m = tr._train_step(state["s"], dev, tr._hyper)
        block(m["loss"])

    r = rate(steps * b, time_windows(window, warmup=window, windows=windows))
    return {
        "mode": mode,
        "depth": c.depth,
        "size": s,
        "batch": b,
        "images_per_s": r["per_s"],
        "ms_per_step": round(1e3 * b / r["per_s"], 1),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.teacher_modes", description=__doc__.splitlines()[0])
    p.add_argument("--depth", type=int, default=18)
    p.add_argument("--size", type=int, default=48)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--windows", type=int, default=2)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    cfg = bench_config(args.depth, args.size, args.batch)
    with tempfile.TemporaryDirectory() as d:
        export = _export(cfg, Path(d))
        rows = [mode_row(m, cfg, export, args.steps, args.windows) for m in ("pose_only", "store", "online")]
    base = rows[0]["ms_per_step"]
    for r in rows:
        r["over_pose_only"] = round(r["ms_per_step"] / base, 2)
    report("teacher_modes", rows, COLUMNS, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
