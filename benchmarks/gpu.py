"""The one short GPU check: ResNet-50 224 px bfloat16 training throughput, MFU, and end-to-end / model-only.

    python -m benchmarks.gpu                # on the GPU machine (< 6 min including compiles)
    python -m benchmarks.gpu --tiny         # the same code on CPU, small sizes (< 2 min): a dry run

Measures, in this order (each result is written to the JSON file as soon as it exists, so a run cut
short still leaves what it measured):

1. model-only training images/s at batch 128 (fixed batch already on the device, donated jitted step)
   and the fraction of the chip's peak bf16 FLOP/s that is (``mfu``; nominal 12 GFLOP per image for
   forward + backward of ResNet-50 at 224 px);
2. end-to-end at batch 128: JPEG-encoded 256-px records (written on the fly into an in-memory
   ``ArraySource``) -> ``Loader`` with 16 threads (decode, Hopenet crop + flip/blur, resize to 224)
   -> host-to-device put -> the same step; ``e2e_over_model`` (target >= 0.6);
3. the Loader alone with the same settings (what the input side can deliver);
4. model-only at batch 256 (and its MFU).

Output: ``$OUT/gpu_results.json`` if ``$OUT`` is set, else ``./gpu_results.json`` (``--out`` overrides).
A hard internal budget (``--budget-s``, default 330 s) skips what would not fit and an alarm stops
the script at the budget, writing what it has.
"""

from __future__ import annotations

import argparse
import concurrent.futures as futures
import itertools
import json
import os
import signal
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np

from benchmarks.common import bench_config, machine_info
from benchmarks.train_step import random_batch
from hpe_jax.data.features import make_example
from hpe_jax.data.pipeline import ArraySource, Loader
from hpe_jax.nn.conv import resolve_conv_path
from hpe_jax.training.trainer import Trainer

# Dense bf16 peak FLOP/s by device kind (vendor datasheets, without sparsity).
PEAK_BF16_FLOPS = {
    "H100": 989e12,  # H100 SXM; H100 PCIe is 756e12
    "H100 PCIe": 756e12,
    "H200": 989e12,
    "A100": 312e12,
    "L4": 121e12,
}
RESNET50_224_TRAIN_FLOPS = 12e9  # forward + backward per image, nominal


class BudgetExceeded(Exception):
    pass


def log(msg: str) -> None:
    print(f"[gpu {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def peak_flops(device_kind: str) -> float | None:
    """Peak dense bf16 FLOP/s for a ``jax.devices()[0].device_kind`` such as 'NVIDIA H100 80GB HBM3'."""
    kind = device_kind.upper()
    for name in sorted(PEAK_BF16_FLOPS, key=len, reverse=True):  # 'H100 PCIe' before 'H100'
        if name.upper() in kind:
            return PEAK_BF16_FLOPS[name]
    return None


class Results:
    """The JSON document, rewritten after every measurement."""

    def __init__(self, path: Path, header: dict):
        self.path = path
        self.doc = {"benchmark": "gpu", **header, "measurements": [], "skipped": [], "complete": False}
        self.write()

    def add(self, row: dict) -> None:
        self.doc["measurements"].append(row)
        log(json.dumps(row, sort_keys=True))
        self.write()

    def skip(self, what: str, why: str) -> None:
        self.doc["skipped"].append({"what": what, "why": why})
        log(f"skipped {what}: {why}")
        self.write()

    def write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.doc, indent=1, sort_keys=True) + "\n")
        tmp.replace(self.path)  # never a half-written file


# ---------------------------------------------------------------------------------------------------
# Data: JPEG records in the shared feature layout.


def jpeg_records(n: int, side: int, threads: int, quality: int = 90) -> list[dict]:
    """``n`` JPEG-encoded ``side``-px examples with a face box in the middle (content: smooth colour
    fields plus noise, so files are photo-sized, ~20-40 KB at 256 px)."""

    def one(i: int) -> dict:
        rng = np.random.default_rng(i)
        base = cv2.resize(rng.integers(0, 256, (8, 8, 3), np.uint8), (side, side), interpolation=cv2.INTER_CUBIC)
        img = np.clip(base.astype(np.int16) + rng.integers(-12, 13, (side, side, 3)), 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        s = float(side)
        yaw, pitch, roll = rng.uniform(-80, 80, 3)
        return make_example(
            id=f"gpu{i:06d}",
            image=buf.tobytes(),
            yaw=float(yaw),
            pitch=float(pitch),
            roll=float(roll),
            face_box=(0.3 * s, 0.35 * s, 0.7 * s, 0.8 * s),
        )

    with futures.ThreadPoolExecutor(threads) as pool:
        return list(pool.map(one, range(n)))


def endless_batches(loader):
    """Batches of epoch 0, 1, 2, ... (the measurement may need more than one pass)."""
    epoch = 0
    while True:
        yield from loader.epoch(epoch)
        epoch += 1


# ---------------------------------------------------------------------------------------------------
# Measurements.


def timed_steps(trainer, state, batches, steps: int, max_s: float):
    """Run up to ``steps`` train steps (stopping early after ``max_s``); one host sync at the end."""
    t = time.perf_counter()
    done = 0
    for batch in batches:
        state, m = trainer.train_step(state, batch)
        done += 1
        if done >= steps or time.perf_counter() - t > max_s:
            break
    jax.block_until_ready((state, m))
    return state, done, time.perf_counter() - t


def make_trainer(args, batch: int):
    cfg = bench_config(
        args.depth, args.size, batch, dtype=args.dtype, conv_path="auto", num_threads=args.loader_threads
    )
    return cfg, Trainer(cfg)


def model_only(args, batch: int, results: Results, peak: float | None):
    """Compile, warm up, time ``args.steps`` steps on one device-resident batch; returns (cfg, trainer, state)."""
    cfg, trainer = make_trainer(args, batch)
    state = trainer.init_state()
    dev_batch = trainer.shard_batch(random_batch(batch, args.size))
    t = time.perf_counter()
    state, _, _ = timed_steps(trainer, state, itertools.repeat(dev_batch), 1, 1e9)
    compile_s = time.perf_counter() - t
    log(f"batch {batch}: compiled + first step in {compile_s:.1f} s")
    state, _, _ = timed_steps(trainer, state, itertools.repeat(dev_batch), args.warmup, 1e9)
    state, done, secs = timed_steps(trainer, state, itertools.repeat(dev_batch), args.steps, args.max_measure_s)
    ips = done * batch / secs
    row = {
        "what": "model_only",
        "depth": args.depth,
        "size": args.size,
        "batch": batch,
        "dtype": args.dtype,
        "conv_path": trainer_conv_path(),
        "steps": done,
        "seconds": round(secs, 3),
        "images_per_s": round(ips, 1),
        "ms_per_step": round(1e3 * secs / done, 2),
        "compile_s": round(compile_s, 1),
        "train_flops_per_image": args.flops_per_image,
    }
    if peak:
        row["mfu"] = round(ips * args.flops_per_image / peak, 4)
        row["peak_flops"] = peak
    stats = device_memory()
    if stats:
        row["device_peak_bytes"] = stats
    results.add(row)
    return cfg, trainer, state, row


def trainer_conv_path() -> str:
    return resolve_conv_path("auto")


def device_memory():
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # not every backend has memory stats (CPU)
        return None
    return stats.get("peak_bytes_in_use")


def end_to_end(args, cfg, trainer, state, source, model_row: dict, results: Results):
    batch = cfg.batch_size
    loader = Loader(source, batch, cfg.crop_spec(), train=True, seed=0, num_threads=args.loader_threads)
    batches = endless_batches(loader)
    state, _, _ = timed_steps(trainer, state, batches, args.warmup, 1e9)  # pool up, prefetch full
    state, done, secs = timed_steps(trainer, state, batches, args.steps, args.max_measure_s)
    batches.close()
    ips = done * batch / secs
    results.add(
        {
            "what": "end_to_end",
            "depth": args.depth,
            "size": args.size,
            "batch": batch,
            "dtype": args.dtype,
            "conv_path": trainer_conv_path(),
            "loader_threads": args.loader_threads,
            "records": len(source),
            "record_side_px": args.record_side,
            "record_format": "jpeg",
            "steps": done,
            "seconds": round(secs, 3),
            "images_per_s": round(ips, 1),
            "e2e_over_model": round(ips / model_row["images_per_s"], 3),
            "target_e2e_over_model": 0.6,
        }
    )
    return state


def loader_alone(args, cfg, source, results: Results):
    batch = cfg.batch_size
    loader = Loader(source, batch, cfg.crop_spec(), train=True, seed=0, num_threads=args.loader_threads)
    batches = endless_batches(loader)
    next(batches)
    # The loader holds `prefetch` finished batches when timing starts; timing 3x the steps keeps that
    # head start a small part of the figure.
    want = 3 * args.steps
    t = time.perf_counter()
    done = 0
    while done < want and time.perf_counter() - t < args.max_measure_s:
        next(batches)
        done += 1
    secs = time.perf_counter() - t
    batches.close()
    results.add(
        {
            "what": "loader_only",
            "size": args.size,
            "batch": batch,
            "loader_threads": args.loader_threads,
            "host_cores": os.cpu_count(),
            "batches": done,
            "prefetched_at_start": loader.prefetch,
            "seconds": round(secs, 3),
            "images_per_s": round(done * batch / secs, 1),
        }
    )


# ---------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.gpu", description=__doc__.splitlines()[0])
    p.add_argument(
        "--tiny",
        "--dry-run",
        dest="tiny",
        action="store_true",
        help="same code on CPU at small sizes (ResNet-18, 64 px, batches 8/16), < 2 min",
    )
    p.add_argument("--batches", default=None, help="model-only batch sizes (default 128,256; tiny 8,16)")
    p.add_argument("--steps", type=int, default=None, help="timed steps per measurement (default 20; tiny 3)")
    p.add_argument("--warmup", type=int, default=None, help="untimed steps after compile (default 3; tiny 1)")
    p.add_argument("--records", type=int, default=None, help="JPEG records (default 2000; tiny 48)")
    p.add_argument("--loader-threads", type=int, default=None, help="Loader threads (default 16; tiny 2)")
    p.add_argument("--budget-s", type=float, default=None, help="hard wall-time budget (default 330; tiny 110)")
    p.add_argument("--max-measure-s", type=float, default=30.0, help="cap on one timed loop")
    p.add_argument("--out", default=None, help="results JSON (default $OUT/gpu_results.json or ./gpu_results.json)")
    return p


def resolve_args(args):
    tiny = args.tiny
    args.depth, args.size, args.record_side = (18, 64, 96) if tiny else (50, 224, 256)
    args.dtype = "bfloat16"
    args.flops_per_image = (
        RESNET50_224_TRAIN_FLOPS if not tiny else RESNET50_224_TRAIN_FLOPS * (1.82 / 4.1) * (64 / 224) ** 2
    )
    args.batches = [int(b) for b in (args.batches or ("8,16" if tiny else "128,256")).split(",")]
    args.steps = args.steps or (3 if tiny else 20)
    args.warmup = args.warmup if args.warmup is not None else (1 if tiny else 3)
    args.records = args.records or (48 if tiny else 2000)
    args.loader_threads = args.loader_threads or (2 if tiny else 16)
    args.budget_s = args.budget_s or (110.0 if tiny else 330.0)
    if args.out is None:
        args.out = str(Path(os.environ["OUT"]) / "gpu_results.json") if os.environ.get("OUT") else "gpu_results.json"
    return args


def main(argv=None) -> int:
    t_start = time.time()
    args = resolve_args(build_parser().parse_args(argv))
    devices = jax.devices()
    log(f"jax {jax.__version__}, backend {jax.default_backend()}, devices {devices}")
    if jax.default_backend() != "gpu" and not args.tiny:
        print(
            f"error: no GPU visible to JAX (backend {jax.default_backend()!r}, devices {devices}); "
            "install jax with CUDA, or run with --tiny for the CPU dry run",
            file=sys.stderr,
        )
        return 2
    kind = devices[0].device_kind
    peak = peak_flops(kind)
    results = Results(
        Path(args.out),
        {
            "machine": machine_info(),
            "device_kind": kind,
            "device_count": len(devices),
            "peak_bf16_flops": peak,
            "tiny": args.tiny,
            "settings": {k: v for k, v in vars(args).items() if k != "out"},
        },
    )
    log(f"device kind {kind!r}, peak bf16 {peak}, writing {args.out}")

    def on_alarm(signum, frame):
        raise BudgetExceeded(f"hard budget of {args.budget_s:.0f} s reached")

    signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(max(1, int(args.budget_s - (time.time() - t_start))))
    left = lambda: args.budget_s - (time.time() - t_start)  # noqa: E731
    try:
        t = time.time()
        source_records = jpeg_records(args.records, args.record_side, max(args.loader_threads, 1))
        source = ArraySource(source_records, name=f"jpeg{args.record_side}x{len(source_records)}")
        mean_kb = np.mean([len(r["image"]) for r in source_records]) / 1024
        log(f"{len(source)} JPEG records ({mean_kb:.1f} KB mean) in {time.time() - t:.1f} s")
        first, rest = args.batches[0], args.batches[1:]
        cfg, trainer, state, row = model_only(args, first, results, peak)
        if left() > 30:
            state = end_to_end(args, cfg, trainer, state, source, row, results)
        else:
            results.skip("end_to_end", f"{left():.0f} s left")
        del state, trainer
        if left() > 20:
            loader_alone(args, cfg, source, results)
        else:
            results.skip("loader_only", f"{left():.0f} s left")
        for b in rest:
            if left() > 90 or args.tiny:
                model_only(args, b, results, peak)
            else:
                results.skip(f"model_only batch {b}", f"{left():.0f} s left, a compile needs ~60-90 s")
        results.doc["complete"] = True
    except BudgetExceeded as e:
        results.skip("remaining measurements", str(e))
    except Exception as e:  # keep what was measured, say what failed
        results.doc["error"] = f"{type(e).__name__}: {e}"
        results.write()
        raise
    finally:
        signal.alarm(0)
        results.doc["wall_s"] = round(time.time() - t_start, 1)
        results.write()
    log(f"done in {time.time() - t_start:.0f} s -> {args.out}")
    for m in results.doc["measurements"]:
        extra = f" mfu {m['mfu']:.1%}" if "mfu" in m else ""
        extra += f" e2e/model {m['e2e_over_model']:.0%}" if "e2e_over_model" in m else ""
        log(f"{m['what']:<11} batch {m['batch']:>4}: {m['images_per_s']:>9.1f} img/s{extra}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
