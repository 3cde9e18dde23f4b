"""The dry-run's plan: what each stage and cell trains on, and a rough time estimate from the datasets'
sizes and a training rate, without building or training anything. The rate is the last
``benchmarks.train_step`` measurement in ``docs/benchmarks/train_step.json`` where a checkout has one,
else the documented constant :data:`THROUGHPUT`; the plan says which.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import jax

from experiments.stages import pretrained_dir
from experiments.sweep import PlannedCell, Sweep
from hpe_jax.configs import Config
from hpe_jax.data import occluder_source
from hpe_jax.data.datasets import builder_module
from hpe_jax.data.refs import DatasetRef
from hpe_jax.lsr import pretrain_config
from hpe_jax.paths import default_data_dir

COMPILE_OVERHEAD_S = 15.0  # jit of the train and eval steps, per cell


# Published sizes of the manually downloaded datasets, for a plan before they are built: 300W-LP
# (per config), AFLW2000-3D, BIWI (all frames; sequences 01-05).
PUBLISHED_SIZES = {
    ("the300w_lp_occluded", "train"): 61225,
    ("aflw2000_3d", "test"): 2000,
    ("biwi_kinect", "test"): 15678,
    ("biwi_kinect", "test_01_05"): 3430,
}


def dataset_sizes(specs: Sequence[str], cfg: Config) -> dict[str, int | None]:
    """Example counts from built datasets' metadata, the builder's declared sizes or the published
    sizes (:data:`PUBLISHED_SIZES`), without building anything."""
    out = {}
    for spec in specs:
        ref = DatasetRef.parse(spec)
        n = None
        try:
            mod = builder_module(ref.builder)
            b = mod.Builder(data_dir=str(cfg.data_dir or default_data_dir()), config=ref.config)
            split = b.info.splits.get(ref.split) if b.info.splits else None
            if split is not None and split.num_examples:
                n = int(split.num_examples)
            else:
                sizes = getattr(b.builder_config, "sizes", None) or getattr(mod.Builder, "SPLIT_SIZES", {})
                n = sizes.get(ref.split)
        except Exception:  # a real dataset that is not there: its published size, if any
            n = None
        n = n if n is not None else PUBLISHED_SIZES.get((ref.builder, ref.split))
        cap = cfg.max_eval_examples if spec in cfg.eval_sets else cfg.max_train_examples
        out[spec] = min(n, cap) if (n is not None and cap) else n
    return out


# Training throughput when no benchmark document is at hand: (reference input side, img/s), scaled by
# the area. CPU: a whole cell's rate on the 2-core AMD EPYC, below the model-only step (data, eval,
# bookkeeping); GPU: an assumption for one recent GPU in bfloat16 (`python -m benchmarks.gpu` measures it).
THROUGHPUT = {
    "cpu": {18: (32, 140.0), 34: (32, 70.0), 50: (224, 2.0)},
    "gpu": {18: (224, 3000.0), 34: (224, 2000.0), 50: (224, 1000.0)},
}
TRAIN_STEP_JSON = Path(__file__).resolve().parent.parent / "docs" / "benchmarks" / "train_step.json"


def measured_throughput(path: Path = TRAIN_STEP_JSON) -> tuple[dict, str] | None:
    """``({depth: (side, img/s)}, source)`` of JAX's CPU train step in a ``benchmarks.train_step``
    document (the largest batch per depth), or None when there is none or it cannot be read."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    rates: dict[int, tuple[int, int, float]] = {}
    for row in doc.get("rows", []):
        if row.get("backend") == "cpu" and row.get("images_per_s"):
            d, side, batch = int(row["depth"]), int(row["size"]), int(row.get("batch", 0))
            if d not in rates or batch > rates[d][1]:
                rates[d] = (side, batch, float(row["images_per_s"]))
    if not rates:
        return None
    return {
        d: (side, rate) for d, (side, _, rate) in rates.items()
    }, f"{path.name} ({doc.get('machine', {}).get('date', 'undated')})"


def throughput(backend: str, depth: int, image_size: int) -> tuple[float, str]:
    """``(img/s, where it came from)`` for training ``depth`` at ``image_size`` on ``backend``."""
    table, source = THROUGHPUT[backend], "estimate.THROUGHPUT, a documented guess"
    measured = measured_throughput() if backend == "cpu" else None
    if measured and depth in measured[0]:
        table, source = measured[0], f"model-only step in {measured[1]}"
    side, rate = table.get(depth, table.get(50) or next(iter(table.values())))
    return rate * (side / image_size) ** 2, source


def augmentation(cfg: Config) -> str:
    return (
        f"crop {cfg.crop_geometry}, train_k {tuple(cfg.train_k)}, shift {cfg.shift:.3g}, flip {cfg.flip_prob}, "
        f"blur {cfg.blur_prob}, {cfg.image_size} px"
    )


def starting_weights(cfg: Config) -> str:
    """What the stages start from, and how their angles are decoded."""
    decoding = (
        cfg.angle_mode or "as recorded by the export it starts from (a Hopenet import: left edges), else bin centres"
    )
    if cfg.teacher_checkpoint:
        start = f"teacher {cfg.teacher_checkpoint}; students from the teacher"
    elif cfg.init_checkpoint:
        start = f"{cfg.init_checkpoint} ({cfg.init_parts})"
    elif cfg.pretrain_epochs is not None:
        start = "the shared pretrained model (trained here from random weights)"
    else:
        start = "random"
    return f"{start}; angle decoding: {decoding}"


def describe_plan(sweep: Sweep, preset: str, base: Config, cells: list[PlannedCell], root: Path) -> str:
    sizes = dataset_sizes([*base.train_sets, base.clean_train_set, *base.eval_sets], base)
    backend = "cpu" if jax.default_backend() == "cpu" else "gpu"
    sourced = {k: throughput(k, base.depth, base.image_size) for k in THROUGHPUT}
    rates = {k: r for k, (r, _) in sourced.items()}
    rate = rates[backend]
    n_train = sum(sizes.get(s) or 0 for s in base.train_sets)
    n_clean = sizes.get(base.clean_train_set) or 0
    n_eval = sum(sizes.get(s) or 0 for s in base.eval_sets)
    lines = [f"sweep {sweep.name} (preset {preset}): {sweep.description}", f"  results: {root}"]
    lines.append("  datasets:")
    for s, n in sizes.items():
        ref = DatasetRef.parse(s)
        published = n is not None and n == PUBLISHED_SIZES.get((ref.builder, ref.split))
        where = f"; manual download into $HPE_MANUAL_DIR/{ref.builder}/" if n is None or published else ""
        lines.append(
            f"    {s}: {n if n is not None else 'not available'} examples"
            + (" (published size, not built yet)" if published else "")
            + where
            + f"; occluders: {occluder_source.describe(s, base.occluder_library)}"
        )
    lines += [
        f"  augmentation (every cell alike): {augmentation(base)}",
        f"  starting weights: {starting_weights(base)}",
    ]
    stages = []  # (training images, evaluated images) per stage; the seconds follow from a rate
    if base.pretrain_epochs is not None and not base.teacher_checkpoint:
        pcfg = pretrain_config(base)
        images = min((pcfg.max_steps or 10**12) * pcfg.batch_size, pcfg.epochs * n_clean)
        stages.append((images, n_eval + (n_clean if sweep.uses_teacher else 0)))
        role = "the teacher" if sweep.uses_teacher else "the cells fine-tune its backbone"
        lines.append(
            f"  stage pretrained (shared, {role}; built once in {pretrained_dir(root.parent, base)}, "
            f"0 s if built): ResNet-{base.depth} on {base.clean_train_set}, {pcfg.epochs} epochs, "
            f"{images:,} training images"
        )
    elif sweep.uses_teacher:
        if base.teacher_checkpoint:  # evaluation and the store only
            stages.append((0, n_eval + n_clean))
            lines.append(
                f"  stage teacher: {base.teacher_checkpoint} evaluated as it is (no training), then the teacher store"
            )
        else:
            images = min((base.max_steps or 10**12) * base.batch_size, base.epochs * n_clean)
            stages.append((images, n_eval + n_clean))
            lines.append(
                f"  stage teacher: ResNet-{base.depth} on {base.clean_train_set}, {base.epochs} epochs, "
                f"{images:,} training images, then the teacher store"
            )

    def seconds(images: int, evaluated: int, r: float) -> float:
        return COMPILE_OVERHEAD_S + images / r + evaluated / (4 * r)

    lines.append(f"  train sets: {', '.join(base.train_sets)} ({n_train} examples)")
    for pc in cells:
        epochs = (pc.config.student_epochs or pc.config.epochs) if pc.cell.student else pc.config.epochs
        images = min((pc.config.max_steps or 10**12) * pc.config.batch_size, epochs * n_train)
        stages.append((images, n_eval))
        diff = ", ".join(f"{k}={v}" for k, v in pc.cell.overrides.items())
        lines.append(
            f"  cell {pc.cell.name} (seed {pc.seed}): {diff}{' [from teacher]' if pc.cell.student else ''}, "
            f"{epochs} epochs, {images:,} training images (~{seconds(images, n_eval, rate):.0f} s on {backend})"
        )
    lines.append(f"  eval sets: {', '.join(base.eval_sets)}")
    if not n_train:
        lines.append(
            "  estimated time: unknown until the training set is built (the README gives the paper preset's GPU hours)"
        )
        return "\n".join(lines)
    total = {k: sum(seconds(i, e, r) for i, e in stages) for k, r in rates.items()}
    lines.append(
        f"  estimated time: ~{total[backend] / 60:.1f} min on {backend} (rough: {rate:.1f} img/s, "
        f"from {sourced[backend][1]})"
    )
    if backend == "cpu":  # a big sweep is planned on a CPU host and run on a GPU
        lines.append(
            f"  on one GPU: ~{total['gpu'] / 3600:.1f} GPU hours (rough: {rates['gpu']:.0f} img/s, "
            f"from {sourced['gpu'][1]})"
        )
    return "\n".join(lines)
