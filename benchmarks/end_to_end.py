"""End-to-end CPU training throughput from the built synthetic TFDS dataset: decode, crop, augment, transfer, step.

    python -m benchmarks.end_to_end [--depth 18] [--size 64] [--batch 32] [--steps 12] [--threads 0]
        [--data-dir DIR] [--dataset synthetic_heads/clean:train] [--json PATH]

The dataset is built into ``--data-dir`` on first use (``clean``: 3000 + 600 images, ~17 s). The
loop is :func:`hpe_jax.training.train.fit`'s: ``Loader`` batches (threaded decode + Hopenet crop + flip/blur),
``Trainer.train_step`` (host -> device put, jitted donated step), metrics kept on the device. The
same step on a fixed device batch gives the model-only rate; ``e2e_over_model`` is their ratio (what
the input pipeline costs when it shares the CPU with the step). Peak host RSS is reported.
"""

from __future__ import annotations

import argparse
import time

from benchmarks.common import bench_config, block, peak_rss_mib, rate, report, usable_cores
from benchmarks.train_step import random_batch
from hpe_jax.builds.datasets import open_source
from hpe_jax.data.pipeline import Loader
from hpe_jax.nn.conv import resolve_conv_path
from hpe_jax.training.trainer import Trainer

COLUMNS = (
    "depth",
    "size",
    "batch",
    "dtype",
    "conv_path",
    "loader_threads",
    "e2e_images_per_s",
    "model_images_per_s",
    "e2e_over_model",
    "peak_rss_mib",
)


def end_to_end_row(
    depth: int, size: int, batch: int, dtype: str, conv_path: str, steps: int, threads: int, dataset: str, data_dir
) -> dict:
    source = open_source(dataset, data_dir)
    cfg = bench_config(depth, size, batch, dtype=dtype, conv_path=conv_path, num_threads=threads)
    loader = Loader(source, batch, cfg.crop_spec(), train=True, seed=0, num_threads=threads)
    if loader.steps_per_epoch < steps + 1:
        raise ValueError(
            f"{dataset} has {loader.steps_per_epoch} batches of {batch}; --steps {steps} needs {steps + 1}"
        )
    trainer = Trainer(cfg)
    state = trainer.init_state()
    batches = loader.epoch(0)
    state, m = trainer.train_step(state, next(batches))  # compile outside the timing
    block((state, m))
    t = time.perf_counter()
    for _ in range(steps):
        state, m = trainer.train_step(state, next(batches))
    block((state, m))
    e2e = rate(steps * batch, [time.perf_counter() - t])
    batches.close()  # stops the loader's prefetch threads
    # Model only: the same compiled step on one batch already on the device.
    dev_batch = trainer.shard_batch(random_batch(batch, size))
    state, m = trainer.train_step(state, dev_batch)
    block((state, m))
    t = time.perf_counter()
    for _ in range(steps):
        state, m = trainer.train_step(state, dev_batch)
    block((state, m))
    model = rate(steps * batch, [time.perf_counter() - t])
    return {
        "backend": "jax-cpu",
        "depth": depth,
        "size": size,
        "batch": batch,
        "dtype": dtype,
        "conv_path": resolve_conv_path(conv_path),
        "loader_threads": threads or usable_cores(),
        "steps": steps,
        "dataset": dataset,
        "e2e_images_per_s": e2e["per_s"],
        "model_images_per_s": model["per_s"],
        "e2e_over_model": round(e2e["per_s"] / model["per_s"], 2),
        "peak_rss_mib": peak_rss_mib(),
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.end_to_end", description=__doc__.splitlines()[0])
    p.add_argument("--depth", type=int, default=18)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--dtype", default="float32")
    p.add_argument("--conv-path", default="auto")
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--threads", type=int, default=0, help="loader threads (0: all cores)")
    p.add_argument("--dataset", default="synthetic_heads/clean:train")
    p.add_argument("--data-dir", default=None, help="TFDS data dir (default: $HPE_DATA_DIR or workdir/tfds)")
    p.add_argument("--json", default=None)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    row = end_to_end_row(
        args.depth,
        args.size,
        args.batch,
        args.dtype,
        args.conv_path,
        args.steps,
        args.threads,
        args.dataset,
        args.data_dir,
    )
    report("end_to_end", [row], COLUMNS, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
