"""Where the time of ``experiments.reproduce`` goes, against the official notebook's way on the same images.

On a fabricated official AFLW2000 tree (``--images`` faces cut from an AFLW2000-3D folder, each in the
clean and the occluded folder) and ``--models`` Hopenet-format ResNet-50 snapshots (random weights), in
one run:

- end to end, each in a fresh process and a fresh work folder (nothing cached): ``python -m
  experiments.reproduce`` and the notebook's way (:mod:`benchmarks.notebook_way`: torch + Pillow,
  ``Resize(260) + CenterCrop(224)``, batches of ``--notebook-batch``); their ratio is the speed-up;
- the parts of a reproduction, in this process: the import, the builds, decoding + the PIL transform
  alone, the first forward (compilation), the bare forward at the evaluation batch on crops in memory,
  and the evaluation of every model as ``reproduce`` runs it (its excess over the bare forward is the
  bookkeeping and what the input pipeline does not hide); and the notebook's transform and torch forward
  alone.

    python -m benchmarks.reproduce [--aflw-dir DIR] [--images 500] [--models 1] [--batch 32] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import report, usable_cores

REPO = Path(__file__).resolve().parent.parent
DUMMY_AFLW = REPO / "data_builders" / "aflw2000_3d" / "dummy_data" / "AFLW2000"
SHARED_AFLW = REPO.parent / "shared" / "data" / "aflw2000_sample"
COLUMNS = ("way", "part", "seconds", "images", "images_per_s", "note")
CONFIGS = ("official", "official_occluded")


def fabricate(root: Path, aflw_dir: Path, images: int, models: int) -> tuple[Path, Path]:
    """``(manual root, models folder)``: the official AFLW2000 folders and Hopenet-format snapshots."""
    import torch

    from benchmarks.torch_resnet import make_torch_resnet
    from tests.helpers.release import fabricate_official_aflw

    manual, model_dir = root / "manual", root / "models"
    fabricate_official_aflw(manual / "aflw2000_3d", aflw_dir, n=images, configs=CONFIGS)
    model_dir.mkdir(parents=True)
    for k in range(models):
        name = "hopenet_robust_alpha1.pkl" if k == 0 else f"Latent_model_0,{10**k - 1}.pkl"
        torch.save(make_torch_resnet(50, hopenet=True, seed=k).state_dict(), model_dir / name)
    return manual, model_dir


def timed_process(argv: list[str], env: dict | None = None) -> tuple[float, str]:
    t = time.perf_counter()
    r = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, env={**os.environ, **(env or {})})
    if r.returncode:
        raise RuntimeError(f"{' '.join(argv[:4])} failed:\n{r.stderr[-3000:]}")
    return time.perf_counter() - t, r.stdout + r.stderr


def end_to_end(root: Path, manual: Path, model_dir: Path, batch: int, notebook_batch: int) -> list[dict]:
    """Both ways, each in its own process: the notebook's, then ours cold (a fresh work folder, so no
    compiled program cached) and warm (the same cache; fresh imports and builds)."""
    n_models = len(list(model_dir.glob("*.pkl")))
    images = n_models * sum(len(list((manual / "aflw2000_3d" / d).glob("*.jpg"))) for d in _folders())
    nb_s, _ = timed_process(
        [sys.executable, "-m", "benchmarks.notebook_way", str(manual), str(model_dir), "--batch", str(notebook_batch)]
    )
    rows = [_row("notebook", "end to end", nb_s, images, f"batch {notebook_batch}, {n_models} model(s)")]
    env = {"HPE_WORKDIR": str(root / "hpe_workdir")}
    for run in ("cold", "warm"):
        ours_s, _ = timed_process(
            [
                sys.executable,
                "-m",
                "experiments.reproduce",
                "--models",
                str(model_dir),
                "--data",
                str(manual),
                "--workdir",
                str(root / f"work_{run}"),
                "--data-dir",
                str(root / f"tfds_{run}"),
                "--batch-size",
                str(batch),
                "--no-progress",
            ],
            env,
        )
        note = f"x{nb_s / ours_s:.2f} the notebook's way; batch {batch}; {run}"
        rows.append(_row("hpe_jax", f"end to end, {run}", ours_s, images, note))
    return rows


def _folders() -> list[str]:
    from hpe_jax.data import official

    return [official.LAYOUTS["aflw2000_3d"][c].images for c in CONFIGS]


def _row(way, part, seconds, images, note="") -> dict:
    return {
        "way": way,
        "part": part,
        "seconds": round(seconds, 2),
        "images": images,
        "images_per_s": round(images / seconds, 2) if images and seconds else None,
        "note": note,
    }


def our_parts(root: Path, manual: Path, model_dir: Path, batch: int) -> list[dict]:
    """The parts of a reproduction, one after the other, in a process of their own: PyTorch, which made
    the snapshots, slows JAX in a process it ran in (glibc's dynamic mmap threshold, docs/performance.md)."""
    out = root / "parts.json"
    argv = [sys.executable, "-m", "benchmarks.reproduce", "--parts-of", str(root), "--batch", str(batch)]
    timed_process([*argv, "--out", str(out)], {"HPE_WORKDIR": str(root / "parts_workdir")})
    return json.loads(out.read_text())


def measure_parts(root: Path, batch: int) -> list[dict]:
    """:func:`our_parts`, in this process."""
    from experiments import reproduction
    from hpe_jax.builds.datasets import ensure_built, open_source
    from hpe_jax.data.pipeline import Loader
    from hpe_jax.evaluation.inference import ExportRunner

    manual, model_dir = root / "manual", root / "models"
    rows, data_dir, threads = [], root / "tfds_parts", 0
    t = time.perf_counter()
    models = reproduction.import_models(reproduction.find_models(model_dir), root / "work_parts" / "models", {})
    rows.append(_row("hpe_jax", "import", time.perf_counter() - t, 0, f"{len(models)} model(s)"))
    refs = reproduction.find_sets(manual, None, say=lambda m: None)
    t = time.perf_counter()
    for ref in refs:
        ensure_built(ref, data_dir, manual_dir=manual / ref.builder)
    rows.append(_row("hpe_jax", "build", time.perf_counter() - t, 0, f"{len(refs)} sets"))
    runner = ExportRunner(models[0].export)
    crops, t = [], time.perf_counter()
    for ref in refs:
        loader = Loader(open_source(ref, data_dir, build=False), batch, runner.crop, train=False, num_threads=threads)
        crops += [b["image"][b["valid"]] for b in loader.epoch(0)]
    n = sum(len(c) for c in crops)
    rows.append(_row("hpe_jax", "decode + transform", time.perf_counter() - t, n, "Loader threads, no model"))
    crops = np.concatenate(crops)
    whole = max(len(crops) - len(crops) % batch, min(len(crops), batch))  # whole batches: no padding
    for b in (batch, 16) if batch != 16 else (batch,):
        t = time.perf_counter()
        runner.run_batched(crops[:b], b)
        rows.append(_row("hpe_jax", f"first forward (compile), batch {b}", time.perf_counter() - t, b))
    for b in (batch, 16) if batch != 16 else (batch,):
        t = time.perf_counter()
        runner.run_batched(crops[:whole], b)
        rows.append(_row("hpe_jax", f"forward, batch {b}", time.perf_counter() - t, whole, "crops in memory"))
    bare = next(r for r in rows if r["part"] == f"forward, batch {batch}")["images_per_s"]
    timing = reproduction.Timing()
    reproduction.evaluate_models(
        models,
        refs,
        data_dir,
        batch_size=batch,
        max_examples=None,
        num_threads=threads,
        timing=timing,
        say=lambda s: None,
    )
    note = (
        f"{100 * (bare / timing.images_per_s - 1):+.0f}% over the bare forward; forward {timing.forward_s:.1f} s, "
        f"waiting for input {timing.input_s:.1f} s"
    )
    rows.append(_row("hpe_jax", "evaluation", timing.seconds, timing.images, note))
    return rows


def notebook_parts(manual: Path, model_dir: Path, batch: int) -> list[dict]:
    """The notebook's transform alone and its torch forward alone, on the same images."""
    import torch

    from benchmarks.notebook_way import load_hopenet, notebook_transform

    paths = [str(p) for d in _folders() for p in sorted((manual / "aflw2000_3d" / d).glob("*.jpg"))]
    t = time.perf_counter()
    x = np.stack([notebook_transform(p, 260) for p in paths])
    rows = [_row("notebook", "decode + transform", time.perf_counter() - t, len(paths), "PIL, one process")]
    net = load_hopenet(next(iter(sorted(model_dir.glob("*.pkl")))))
    with torch.no_grad():
        net(torch.from_numpy(x[:batch]))
        t = time.perf_counter()
        for s in range(0, len(x), batch):
            net(torch.from_numpy(x[s : s + batch]))
    rows.append(_row("notebook", "forward", time.perf_counter() - t, len(x), f"torch eval, batch {batch}"))
    torch.set_flush_denormal(True)  # the control: PyTorch with denormals flushed, as XLA:CPU runs
    with torch.no_grad():
        t = time.perf_counter()
        for s in range(0, len(x), batch):
            net(torch.from_numpy(x[s : s + batch]))
    rows.append(_row("notebook", "forward, denormals flushed", time.perf_counter() - t, len(x), "a control"))
    torch.set_flush_denormal(False)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.reproduce", description=__doc__.split("\n\n")[0])
    default_dir = SHARED_AFLW if SHARED_AFLW.is_dir() else DUMMY_AFLW
    p.add_argument(
        "--aflw-dir", type=Path, default=default_dir, help=f"AFLW2000-3D images + .mat (default {default_dir})"
    )
    p.add_argument("--images", type=int, default=500, help="faces per folder (clean and occluded)")
    p.add_argument("--models", type=int, default=1, help="Hopenet-format models (reproduce evaluates each)")
    p.add_argument("--batch", type=int, default=32, help="our evaluation batch (reproduce's --batch-size)")
    p.add_argument("--notebook-batch", type=int, default=16)
    p.add_argument("--skip-end-to-end", action="store_true", help="the parts only")
    p.add_argument("--json", default=None)
    p.add_argument("--parts-of", type=Path, help=argparse.SUPPRESS)  # the parts' own process (our_parts)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.parts_of:
        args.out.write_text(json.dumps(measure_parts(args.parts_of, args.batch)))
        return 0
    if not args.aflw_dir.is_dir() or not list(args.aflw_dir.glob("image*.mat")):
        print(f"error: --aflw-dir {args.aflw_dir}: no AFLW2000-3D image*.mat files", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(usable_cores())
    with tempfile.TemporaryDirectory(prefix="bench_reproduce_") as tmp:
        root = Path(tmp)
        manual, model_dir = fabricate(root, args.aflw_dir, args.images, args.models)
        rows = [] if args.skip_end_to_end else end_to_end(root, manual, model_dir, args.batch, args.notebook_batch)
        rows += our_parts(root, manual, model_dir, args.batch)
        rows += notebook_parts(manual, model_dir, args.notebook_batch)
    report(
        "reproduce",
        rows,
        COLUMNS,
        args.json,
        extra={"images_per_folder": args.images, "models": args.models, "aflw_dir": args.aflw_dir.name},
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
