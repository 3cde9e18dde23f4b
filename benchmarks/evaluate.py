"""Evaluation throughput: images/s of ``Trainer.predict`` (model only, fixed device batch) and of
``Trainer.evaluate`` over an evaluation ``Loader`` (decode + fixed crop + predict + MAE).

    python -m benchmarks.evaluate [--depths 18] [--sizes 64] [--batch 64] [--batches 8]
        [--source tfds|memory] [--data-dir DIR] [--json PATH]
"""

from __future__ import annotations

import argparse
import time

import jax

from benchmarks.common import bench_config, parse_int_list, rate, report
from benchmarks.input_pipeline import open_bench_source
from benchmarks.train_step import random_batch
from hpe_jax.data.pipeline import Loader, SubsetSource
from hpe_jax.nn.conv import resolve_conv_path
from hpe_jax.training.trainer import Trainer

COLUMNS = ("depth", "size", "batch", "dtype", "conv_path", "predict_images_per_s", "evaluate_images_per_s")


def eval_row(depth: int, size: int, batch: int, dtype: str, conv_path: str, batches: int, source) -> dict:
    cfg = bench_config(depth, size, batch, dtype=dtype, conv_path=conv_path)
    trainer = Trainer(cfg)
    state = trainer.init_state()
    images = jax.device_put(random_batch(batch, size)["image"], trainer.data_sharding)
    trainer.predict(state, images)  # compile
    t = time.perf_counter()
    for _ in range(batches):
        trainer.predict(state, images)  # returns numpy: one host sync per batch, as evaluation does
    predict = rate(batches * batch, [time.perf_counter() - t])
    loader = Loader(SubsetSource(source, batches * batch), batch, cfg.crop_spec(), train=False)
    t = time.perf_counter()
    trainer.evaluate(state, loader)
    evaluate = rate(batches * batch, [time.perf_counter() - t])
    return {
        "backend": f"jax-{jax.default_backend()}",
        "depth": depth,
        "size": size,
        "batch": batch,
        "dtype": dtype,
        "conv_path": resolve_conv_path(conv_path),
        "batches": batches,
        "source": source.name,
        "predict_images_per_s": predict["per_s"],
        "evaluate_images_per_s": evaluate["per_s"],
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.evaluate", description=__doc__.splitlines()[0])
    p.add_argument("--depths", type=parse_int_list, default=[18])
    p.add_argument("--sizes", type=parse_int_list, default=[64])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--batches", type=int, default=8)
    p.add_argument("--dtype", default="float32")
    p.add_argument("--conv-path", default="auto")
    p.add_argument("--source", choices=("tfds", "memory"), default="tfds")
    p.add_argument("--data-dir", default=None)
    p.add_argument("--json", default=None)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    source = open_bench_source(args.source, args.data_dir, args.batches * args.batch)
    rows = [
        eval_row(d, s, args.batch, args.dtype, args.conv_path, args.batches, source)
        for d in args.depths
        for s in args.sizes
    ]
    report("evaluate", rows, COLUMNS, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
