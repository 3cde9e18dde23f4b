"""Model-only training step, JAX vs PyTorch (CPU): images/s for depth x resolution x batch x conv path x dtype.

    python -m benchmarks.train_step [--depths 18,50] [--sizes 64,224] [--batches 32]
        [--conv-paths im2col,lax] [--dtypes float32] [--stem frozen|trained] [--steps 5] [--windows 3]
        [--no-torch] [--json PATH]

JAX: :class:`hpe_jax.training.train.Trainer`'s jitted step (donated state, default config: Adam with Hopenet's
groups — heads at 5x — loss CE + alpha * MSE of the expected angle, BatchNorm in train mode) on a
fixed random uint8 batch already on the device. PyTorch: the same ResNet + three 66-bin heads
(``benchmarks.torch_resnet``), the same groups, loss, batch and normalisation,
``torch.set_num_threads(cores)``. Neither side syncs with the host inside a timed window.
``ratio`` = JAX / PyTorch images/s.

Each framework runs in a process of its own (``--isolation process``, the default), its windows
still taken in turn with the other's: in one process, glibc's dynamic mmap threshold, raised by
PyTorch's frees of large buffers, moves JAX's later allocations onto the heap and changes both
figures by about 10% (``docs/performance.md``). ``--isolation none`` runs both in one process.

``--stem frozen`` (the default: Hopenet's and the paper's groups, and the setting the
PyTorch yardstick was measured with) gives the stem lr 0 on both sides, so neither computes any
gradient below ``layer1``; ``--stem trained`` trains it on both (the ``default`` preset's cells).

``--pairs 18x64,50x224`` measures just those (depth, size) points instead of the full product.
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing
import tempfile
import time
import traceback

import numpy as np

from benchmarks.common import bench_config, block, parse_int_list, parse_str_list, rate, report, usable_cores
from hpe_jax.training.configs import get_config

# jax, torch and the hpe_jax modules that import jax stay inside the functions that need them: each
# runner's spawned process (RunnerProcess) re-imports this module, and the PyTorch one must not load jax
# nor the JAX one torch.

COLUMNS = (
    "backend",
    "depth",
    "size",
    "batch",
    "dtype",
    "conv_path",
    "stem",
    "isolation",
    "images_per_s",
    "ms_per_step",
    "compile_s",
    "ratio_jax_torch",
)


def random_batch(batch: int, size: int, seed: int = 0) -> dict:
    """uint8 images and in-range angles, as the Loader yields them."""
    rng = np.random.default_rng(seed)
    return {
        "image": rng.integers(0, 256, (batch, size, size, 3), np.uint8),
        "angles": rng.uniform(-90, 90, (batch, 3)).astype(np.float32),
        "valid": np.ones((batch,), bool),
    }


# ---------------------------------------------------------------------------------------------------
# JAX


STEMS = ("frozen", "trained")


def frozen_stem_overrides(depth: int, workdir) -> dict:
    """Config overrides for an lr-0 stem: the config demands weights to start from (a random stem would
    stay random), so the seed-0 model is exported into ``workdir`` and named as ``init_checkpoint``."""
    from hpe_jax.nn.checkpoint import export_model
    from hpe_jax.nn.export_meta import model_record
    from hpe_jax.nn.networks import create_model
    from hpe_jax.training.trainer import split_model

    _, params, batch_stats = split_model(create_model(depth, conv_path="lax"))
    path = export_model(f"{workdir}/init_r{depth}", params, batch_stats, model_record(depth, 224))
    return {"lr_mult_stem": 0.0, "init_checkpoint": str(path)}


def jax_runner(depth: int, size: int, batch: int, conv_path: str, dtype: str, *, stem: str = "frozen"):
    """``(run(n_steps), row)``: compiled JAX train step on a device batch; ``row`` has its settings."""
    import jax

    from hpe_jax.nn.conv import resolve_conv_path
    from hpe_jax.training.trainer import Trainer

    cfg = bench_config(depth, size, batch, conv_path=conv_path, dtype=dtype)
    with tempfile.TemporaryDirectory(prefix="hpe_bench_") as workdir:  # the weights are read at init
        trainer = Trainer(cfg.replace(**frozen_stem_overrides(depth, workdir)) if stem == "frozen" else cfg)
        state = trainer.init_state()
    holder = {"state": state}
    dev_batch = trainer.shard_batch(random_batch(batch, size))

    def run(n):
        state = holder["state"]
        for _ in range(n):
            state, metrics = trainer.train_step(state, dev_batch)  # already on device: put is a no-op
        block((state, metrics))  # the only host sync of the window
        holder["state"] = state

    t = time.perf_counter()
    run(1)  # compile + first step
    row = {
        "backend": f"jax-{jax.default_backend()}",
        "depth": depth,
        "size": size,
        "batch": batch,
        "dtype": dtype,
        "conv_path": resolve_conv_path(conv_path),
        "stem": stem,
        "compile_s": round(time.perf_counter() - t, 1),
    }
    return run, row


# ---------------------------------------------------------------------------------------------------
# PyTorch: the same network, torchvision's ResNet v1.5 layout + Hopenet's heads (benchmarks.torch_resnet).


def torch_model(depth: int):
    from benchmarks.torch_resnet import BLOCKS, TorchResNet

    block, layers = BLOCKS[depth]
    model = TorchResNet(block, layers, hopenet=True)
    del model.fc_finetune  # vestigial in Hopenet (never called): no part of the step
    return model


def torch_runner(
    depth: int,
    size: int,
    batch: int,
    dtype: str,
    *,
    channels_last: bool = False,
    threads: int | None = None,
    stem: str = "frozen",
):
    """``(run(n_steps), row)`` for the same step in PyTorch."""
    import torch

    from hpe_jax.data.pipeline import IMAGENET_MEAN, IMAGENET_STD
    from hpe_jax.nn.bins import bin_centres

    cfg = get_config("default")
    # XLA:CPU flushes denormals; PyTorch does not by default, and this step produces them (12x slower
    # without: docs/performance.md). Compare against PyTorch's fast setting. The flag is per
    # thread and OpenMP workers copy it when created, so it must precede set_num_threads.
    torch.set_flush_denormal(True)
    torch.set_num_threads(threads or usable_cores())
    torch.manual_seed(0)
    model = torch_model(depth).train()
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    model = model.to(memory_format=fmt)
    # The JAX side's groups: heads at 5x; the stem frozen (no gradient below layer1) or at the stages' lr.
    stem_params = list(model.conv1.parameters()) + list(model.bn1.parameters())
    for p in stem_params:
        p.requires_grad_(stem == "trained")
    heads = [p for n, p in model.named_parameters() if n.startswith("fc_")]
    stages = [p for n, p in model.named_parameters() if n.startswith("layer")]
    groups = [{"params": stages, "lr": cfg.lr}, {"params": heads, "lr": cfg.lr * cfg.lr_mult_heads}]
    if stem == "trained":
        groups.append({"params": stem_params, "lr": cfg.lr * cfg.lr_mult_stem})
    opt = torch.optim.Adam(groups)
    b = random_batch(batch, size)
    images = torch.from_numpy(b["image"])
    angles = torch.from_numpy(b["angles"])
    bins = torch.floor((angles + 99.0) / 3.0).long()
    centres = torch.from_numpy(bin_centres().astype(np.float32))
    mean = torch.from_numpy(IMAGENET_MEAN)
    std = torch.from_numpy(IMAGENET_STD)
    autocast = dtype == "bfloat16"

    def step():
        x = ((images.float() / 255.0 - mean) / std).permute(0, 3, 1, 2).contiguous(memory_format=fmt)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            _, heads = model(x)
        logits = torch.stack(heads, 1).float()
        ce = torch.nn.functional.cross_entropy(logits.reshape(-1, 66), bins.reshape(-1), reduction="none").reshape(
            -1, 3
        )
        pred = (torch.softmax(logits, -1) * centres).sum(-1)
        loss = (ce.mean(0) + cfg.alpha * ((pred - angles) ** 2).mean(0)).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    def run(n):
        torch.set_flush_denormal(True)  # again: running JAX in this process in between resets it
        for _ in range(n):
            loss = step()
        loss.item()  # torch CPU ops are synchronous; one read per window as on the JAX side

    t = time.perf_counter()
    run(1)
    row = {
        "backend": "torch-cpu",
        "depth": depth,
        "size": size,
        "batch": batch,
        "dtype": dtype,
        "conv_path": "channels_last" if channels_last else "nchw",
        "stem": stem,
        "compile_s": round(time.perf_counter() - t, 1),
        "threads": torch.get_num_threads(),
    }
    return run, row


# ---------------------------------------------------------------------------------------------------


def parse_pairs(text: str) -> list[tuple[int, int]]:
    """``"18x64,50x224"`` -> ``[(18, 64), (50, 224)]``."""
    out = []
    for item in parse_str_list(text):
        try:
            d, s = item.lower().split("x")
            out.append((int(d), int(s)))
        except ValueError:
            raise argparse.ArgumentTypeError(f"pair {item!r} must look like DEPTHxSIZE, e.g. 18x64") from None
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.train_step", description=__doc__.splitlines()[0])
    p.add_argument("--depths", type=parse_int_list, default=[18, 50])
    p.add_argument("--sizes", type=parse_int_list, default=[64, 224])
    p.add_argument("--pairs", type=parse_pairs, default=None, help="DEPTHxSIZE list instead of depths x sizes")
    p.add_argument("--batches", type=parse_int_list, default=[32])
    p.add_argument("--conv-paths", type=parse_str_list, default=["auto"])
    p.add_argument("--dtypes", type=parse_str_list, default=["float32"])
    p.add_argument(
        "--stem",
        choices=STEMS,
        default="frozen",
        help="frozen: lr 0 on both sides, as Hopenet and the paper (default); trained: both train it",
    )
    p.add_argument(
        "--isolation",
        choices=("process", "none"),
        default="process",
        help="process: each framework in a process of its own (default); none: all in this one",
    )
    p.add_argument("--steps", type=int, default=5, help="steps per timed window")
    p.add_argument("--windows", type=int, default=3)
    p.add_argument("--no-torch", action="store_true")
    p.add_argument(
        "--torch-channels-last",
        action="store_true",
        help="PyTorch in channels_last (measured ~10x slower here than its default NCHW)",
    )
    p.add_argument("--json", default=None)
    return p


def measure_interleaved(runners: list, steps: int, windows: int) -> list[list[float]]:
    """Seconds per window for each runner, windows taken in turn (A B A B ...) after one warm-up each,
    so load from other processes on a shared machine hits every side alike and the ratio stays fair."""
    for run in runners:
        run(1)
    secs = [[] for _ in runners]
    for _ in range(windows):
        for k, run in enumerate(runners):
            t = time.perf_counter()
            run(steps)
            secs[k].append(time.perf_counter() - t)
    return secs


def _serve(conn, make, kwargs):
    """Child process of :class:`RunnerProcess`: build the runner, then run windows on request."""
    try:
        run, row = make(**kwargs)
        conn.send(("ready", row))
        while (n := conn.recv()) is not None:
            run(n)
            conn.send(("done", None))
    except Exception:  # the parent re-raises it with the child's traceback
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


class RunnerProcess:
    """A runner built and run in a spawned process of its own; ``run(n)`` blocks until its window ends."""

    def __init__(self, make, **kwargs):
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, make, kwargs), daemon=True)
        self._proc.start()
        child.close()
        self.row = self._reply()

    def _reply(self):
        try:
            kind, value = self._conn.recv()
        except EOFError:  # killed (e.g. out of memory) or exited without a word
            self._proc.join(timeout=30)
            raise RuntimeError(
                f"benchmark runner process exited with code {self._proc.exitcode} before replying"
            ) from None
        if kind == "error":
            self.close()
            raise RuntimeError(f"benchmark runner process failed:\n{value}")
        return value

    def run(self, n: int):
        self._conn.send(n)
        self._reply()

    def close(self):
        if self._proc.is_alive():
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._proc.join(timeout=30)
        if self._proc.is_alive():
            self._proc.kill()


def build_runners(args, depth, size, batch, dtype) -> list:
    """``(run, row, close)`` for PyTorch (unless ``--no-torch``) and each JAX conv path."""
    specs = []
    if not args.no_torch:
        specs.append(
            (
                torch_runner,
                dict(
                    depth=depth,
                    size=size,
                    batch=batch,
                    dtype=dtype,
                    channels_last=args.torch_channels_last,
                    stem=args.stem,
                ),
            )
        )
    specs += [
        (jax_runner, dict(depth=depth, size=size, batch=batch, conv_path=cp, dtype=dtype, stem=args.stem))
        for cp in args.conv_paths
    ]
    runners = []
    for make, kwargs in specs:
        if args.isolation == "process":
            proc = RunnerProcess(make, **kwargs)
            runners.append((proc.run, dict(proc.row, isolation="process"), proc.close))
        else:
            run, row = make(**kwargs)
            runners.append((run, dict(row, isolation="none"), lambda: None))
    return runners


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    pairs = args.pairs or list(itertools.product(args.depths, args.sizes))
    rows = []
    for (depth, size), batch, dtype in itertools.product(pairs, args.batches, args.dtypes):
        runners = build_runners(args, depth, size, batch, dtype)
        try:
            secs = measure_interleaved([run for run, _, _ in runners], args.steps, args.windows)
        finally:
            for _, _, close in runners:
                close()
        group = []
        for (_, row, _), s in zip(runners, secs):
            r = rate(args.steps * batch, s)
            row.update(
                images_per_s=r["per_s"],
                best_images_per_s=r["best_per_s"],
                ms_per_step=round(1e3 * batch / r["per_s"], 1),
                steps_per_window=args.steps,
                windows=args.windows,
            )
            group.append(row)
        if not args.no_torch:
            for row in group[1:]:
                row["ratio_jax_torch"] = round(row["images_per_s"] / group[0]["images_per_s"], 2)
        for row in group:
            print(
                f"  {row['backend']} r{depth} {size}px b{batch} {dtype} {row['conv_path']}: "
                f"{row['images_per_s']} img/s",
                flush=True,
            )
        rows += group
    report("train_step", rows, COLUMNS, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
