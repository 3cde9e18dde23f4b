"""Experiment configuration as code: one frozen dataclass, named presets, ``key=value`` overrides.

Every field is documented once, here. A sweep is a preset plus a list of overrides per cell
(:mod:`experiments.grid`); the resolved config is saved with every result.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
from typing import Any

from hpe_jax.core.names import (
    BN_MODES,
    CONV_PATHS,
    DEPTHS,
    DTYPE_NAMES,
    EXPECTATION_MODES,
    MAX_IMAGE_SIZE,
    check_alpha,
    check_beta,
)
from hpe_jax.data.crop_spec import CropSpec
from hpe_jax.data.occluder_source import check_paper_occluders


def doc(default, text: str):
    """A config field's default and its one-line doc, carried by the field (``--help`` lists them)."""
    return dataclasses.field(default=default, metadata={"doc": text})


@dataclasses.dataclass(frozen=True)
class Config:
    # --- identity -------------------------------------------------------------------------------
    preset: str = doc("default", "name of the preset this config was derived from")
    seed: int = doc(0, "model init, data order and augmentation")

    # --- model ----------------------------------------------------------------------------------
    depth: int = doc(18, "ResNet depth: 18, 34 or 50 (paper: 50)")
    conv_path: str = doc("auto", '"auto" (hybrid on CPU, lax elsewhere), "hybrid", "lax" or "im2col"')
    dtype: str = doc("float32", 'compute dtype: "float32" or "bfloat16" (params stay float32)')
    angle_mode: str | None = doc(
        None,
        'expected-angle formula: "centre" (paper) or "hopenet" (left edges); None: the init_checkpoint\'s (else '
        'teacher_checkpoint\'s) recorded mode, "centre" without either (hpe_jax.training.train.resolve_angle_mode)',
    )
    bn_mode: str = doc(
        "train",
        'BatchNorm in training: "train" (batch stats, running stats updated), "frozen" (running stats used and kept, '
        'as a BN left in eval mode) or "hopenet" (the official fine-tuning: the blocks\' bn1/bn2/bn3 frozen, the stem '
        "bn1 and the downsample BNs in train mode; hpe_jax.nn.model.bn_use_for)",
    )

    # --- data -----------------------------------------------------------------------------------
    data_dir: str | None = doc(None, "TFDS data dir (default: $HPE_DATA_DIR, $TFDS_DATA_DIR or ./workdir/tfds)")
    train_sets: tuple[str, ...] = doc(("synthetic_heads/occluded:train",), "concatenated training sets")
    clean_train_set: str = doc("synthetic_heads/clean:train", "clean twins (teacher stage, teacher store)")
    eval_sets: tuple[str, ...] = doc(("synthetic_heads/occluded:test", "synthetic_heads/clean:test"), "MAE per set")
    max_train_examples: int | None = doc(None, "cap per training set (smoke runs)")
    max_eval_examples: int | None = doc(None, "cap per evaluation set")
    image_size: int = doc(48, "model input side in pixels (paper: 224)")
    train_k: tuple[float, float] = doc((0.2, 0.4), "Hopenet's loosening factor range in training")
    eval_k: float = doc(0.2, "fixed loosening factor at evaluation")
    flip_prob: float = doc(0.5, "horizontal flip probability in training")
    blur_prob: float = doc(0.05, "blur probability in training")
    shift: float = doc(16.0 / 240.0, "max random shift in training, fraction of crop size (squash only)")
    crop_geometry: str = doc(
        "squash",
        '"squash" (the loosened box warped to a square) or "keep_aspect" (Hopenet\'s box, then Scale(240) + '
        "RandomCrop(224) in training, Scale(224) + CenterCrop(224) at evaluation, as torchvision's PIL transforms); "
        "the official pre-cropped sets always use the whole image (hpe_jax.data.crops)",
    )
    num_threads: int = doc(0, "input-pipeline threads (0: the CPUs this process may use, os.sched_getaffinity)")

    # --- optimisation ---------------------------------------------------------------------------
    batch_size: int = doc(32, "global batch (split over devices)")
    epochs: int = doc(4, "passes over the training data")
    student_epochs: int | None = doc(2, "epochs of the LSR student (stage 2); None: same as epochs")
    student_lr: float | None = doc(1e-4, "lr of the LSR student (fine-tuning the teacher); None: same as lr")
    student_lr_schedule: str | None = doc(
        None, 'lr_schedule of the LSR student ("constant" suits a stopping rule); None: same as lr_schedule'
    )
    student_bn_mode: str = doc(
        "frozen",
        "BatchNorm of the student: the store's latents are the teacher's in eval mode, so a \"frozen\" student "
        'regresses the very latent it produces at test time; "train" matches batch-stat latents instead; "hopenet" as '
        "bn_mode",
    )
    max_steps: int | None = doc(None, "stop early after this many steps (tests; 0: evaluate the initial weights)")
    student_train_examples: int | None = doc(
        None,
        "train on the first N examples of each training set only (the same ids for every beta and seed; the "
        "teacher and pretraining stages never: they train on their whole set); None: all of it",
    )
    train_holdout: int = doc(
        0,
        "the last N examples of each training set are never trained on by this stage (a teacher or pretraining stage "
        "trains on its whole clean set, their clean twins included); those of the first set are the validation set "
        "of the stopping rule (plateau_checks)",
    )
    plateau_checks: int = doc(
        0,
        "stopping rule: the validation error (mean MAE on the held-out examples) is checked every eval_every_epochs "
        "(in place of the eval sets, evaluated at the end), and training stops once it improved by less than "
        "plateau_tol over the last N checks; epochs (student_epochs) is the cap; 0: no rule, every epoch runs",
    )
    plateau_tol: float = doc(0.01, "the stopping rule's relative improvement (0.01: 1%)")
    lr: float = doc(3e-4, "Adam learning rate of the residual stages (paper: 1e-5 from pretrained)")
    lr_mult_stem: float = doc(
        1.0,
        "multiplier for conv1/bn1 (Hopenet, from ImageNet weights: 0 = frozen; 1 here because the synthetic presets "
        "train from scratch)",
    )
    lr_mult_stages: float = doc(1.0, "multiplier for layer1..layer4")
    lr_mult_heads: float = doc(5.0, "multiplier for fc_yaw/fc_pitch/fc_roll (Hopenet: 5)")
    lr_schedule: str = doc(
        "constant",
        '"constant", or "cosine": linear warm-up to lr, cosine decay to 0 at the run\'s last step (every group keeps '
        "its multiplier)",
    )
    warmup_frac: float = doc(0.05, "cosine: fraction of the run's steps spent warming up from 0")
    alpha: float = doc(2.0, "regression weight in the multi-loss (paper's best: 2)")
    beta: float = doc(0.0, "latent-loss weight: (1 - beta) * pose + beta * latent (0: no latent loss)")

    # --- teacher / student ----------------------------------------------------------------------
    init_checkpoint: str | None = doc(None, "initialise from this model export (student from teacher)")
    init_parts: str = doc(
        "all",
        'what init_checkpoint initialises: "all", or "backbone" (everything but fc_yaw/fc_pitch/fc_roll: the heads '
        "start fresh, as from ImageNet weights)",
    )
    pretrain_epochs: int | None = doc(
        None,
        "epochs of the shared pretraining stage (clean set, pose loss at alpha 1, built once per config under "
        "<workdir>/pretrained/): alpha cells fine-tune its backbone, it is the beta sweeps' teacher; None: no "
        "pretraining stage (paper: imported weights)",
    )
    teacher_checkpoint: str | None = doc(None, "pretrained teacher model export; with it the sweeps train no teacher")
    teacher_store: str | None = doc(None, "teacher-latent store dir (latent loss, store mode)")
    teacher_mode: str = doc("store", '"store" (precomputed latents) or "online" (frozen teacher in step)')
    occluder_library: str | None = doc(
        None,
        "where occluders pasted on real faces come from while this run builds its datasets: a library dir "
        '(hpe-extract-occluders) or "synthetic" (the embedded default library); None: $HPE_OCCLUDER_LIBRARY, '
        "else the synthetic library (refused by the paper preset)",
    )

    # --- bookkeeping ----------------------------------------------------------------------------
    log_every_steps: int = doc(20, "metrics.jsonl / progress-bar refresh interval")
    checkpoint_every_steps: int = doc(200, "periodic checkpoint interval (plus end of every epoch)")
    keep_checkpoints: int = doc(2, "periodic checkpoints kept for resume")
    best_metric: str | None = doc(None, 'keep the best checkpoint by this eval metric, e.g. "mean"')
    eval_every_epochs: int = doc(0, "evaluate on eval_sets every N epochs during training (0: end only)")
    tensorboard: bool = doc(
        False,
        "also write the logged scalars as TensorBoard events (<run>/tensorboard/; needs the tensorboard extra: "
        "tensorboardX)",
    )

    def check_occluders(self) -> Config:
        """What a run checks before it builds data (not part of :meth:`validate`, which describes a
        config, not a run): the paper preset pastes occluders on real faces only from a named library."""
        check_paper_occluders(
            self.preset,
            (*self.train_sets, self.clean_train_set, *self.eval_sets),
            self.occluder_library,
            strict=self.preset in PAPER_PRESETS,
        )
        return self

    @property
    def latent_loss(self) -> str:
        """Where the latent loss's target comes from: ``"none"`` (beta = 0, pose loss only), ``"store"``
        (precomputed teacher latents) or ``"online"`` (the frozen teacher inside the train step)."""
        return self.teacher_mode if self.beta > 0 else "none"

    def crop_spec(self) -> CropSpec:
        return CropSpec(
            image_size=self.image_size,
            train_k=tuple(self.train_k),
            eval_k=self.eval_k,
            flip_prob=self.flip_prob,
            blur_prob=self.blur_prob,
            shift=self.shift,
            geometry=self.crop_geometry,
        )

    def validate(self) -> Config:
        is_int = _is_int
        check_alpha(self.alpha)
        check_beta(self.beta)
        _check_values(self)
        checks = [
            (self.depth in DEPTHS, f"depth must be one of {sorted(DEPTHS)}, got {self.depth!r}"),
            (self.conv_path in CONV_PATHS, f"conv_path must be one of {CONV_PATHS}, got {self.conv_path!r}"),
            (self.dtype in DTYPE_NAMES, f"dtype must be one of {sorted(DTYPE_NAMES)}, got {self.dtype!r}"),
            (
                self.angle_mode is None or self.angle_mode in EXPECTATION_MODES,
                f"angle_mode must be None or one of {EXPECTATION_MODES}, got {self.angle_mode!r}",
            ),
            (self.bn_mode in BN_MODES, f"bn_mode must be one of {BN_MODES}, got {self.bn_mode!r}"),
            (
                self.crop_geometry in CROP_GEOMETRIES,
                f"crop_geometry must be one of {CROP_GEOMETRIES}, got {self.crop_geometry!r}",
            ),
            (
                self.student_bn_mode in BN_MODES,
                f"student_bn_mode must be one of {BN_MODES}, got {self.student_bn_mode!r}",
            ),
            (self.init_parts in INIT_PARTS, f"init_parts must be one of {INIT_PARTS}, got {self.init_parts!r}"),
            (
                self.teacher_mode in ("store", "online"),
                f"teacher_mode must be 'store' or 'online', got {self.teacher_mode!r}",
            ),
            (self.batch_size > 0, f"batch_size must be positive, got {self.batch_size}"),
            (self.epochs > 0, f"epochs must be positive, got {self.epochs}"),
            (self.lr > 0, f"lr must be positive, got {self.lr}"),
            (
                is_int(self.image_size) and 32 <= self.image_size <= MAX_IMAGE_SIZE,
                f"image_size must be an integer in [32, {MAX_IMAGE_SIZE}], got {self.image_size!r}",
            ),
            (
                is_int(self.batch_size) and self.batch_size <= MAX_BATCH_SIZE,
                f"batch_size must be an integer <= {MAX_BATCH_SIZE}, got {self.batch_size!r}",
            ),
            (
                isinstance(self.eval_k, (int, float)) and 0 < self.eval_k <= 1,
                f"eval_k must be in (0, 1], got {self.eval_k!r}",
            ),
            (
                len(self.train_k) == 2 and 0 < self.train_k[0] <= self.train_k[1] <= 1,
                f"train_k must be (lo, hi) with 0 < lo <= hi <= 1, got {self.train_k!r}",
            ),
            (
                isinstance(self.shift, (int, float)) and 0 <= self.shift <= 0.5,
                f"shift must be in [0, 0.5], got {self.shift!r}",
            ),
            (
                isinstance(self.warmup_frac, (int, float)) and 0 <= self.warmup_frac < 1,
                f"warmup_frac must be in [0, 1), got {self.warmup_frac!r}",
            ),
            (len(self.train_sets) > 0, "train_sets is empty"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"invalid config: {msg}")
        if self.lr_mult_stem == 0 and not (self.init_checkpoint or self.teacher_checkpoint):
            raise ValueError(
                f"invalid config: lr_mult_stem=0 freezes the stem, but neither init_checkpoint nor "
                f"teacher_checkpoint is set (the stem would stay random): set {INIT_HINT}, or "
                f"{TEACHER_HINT} (students of a pretrained teacher), or lr_mult_stem=1 to train from scratch"
            )
        return self

    def replace(self, **overrides) -> Config:
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise unknown_field_error(unknown[0], names)
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> Config:
        names = {f.name: f for f in dataclasses.fields(cls)}
        kw = {}
        for k, v in d.items():
            if k not in names:
                raise unknown_field_error(k, names)
            kw[k] = tuple(v) if isinstance(v, list) else v
        return cls(**kw)


INIT_PARTS = ("all", "backbone")
CROP_GEOMETRIES = ("squash", "keep_aspect")  # "whole_image" is the official sets' own rule, not a choice

INIT_HINT = (
    "init_checkpoint=workdir/imagenet_r50 after `python -m hpe_jax.pretrained import resnet50-0676ba61.pth "
    "--out workdir/imagenet_r50`"
)
TEACHER_HINT = (
    "teacher_checkpoint=workdir/hopenet after `python -m hpe_jax.pretrained import hopenet_robust_alpha1.pkl "
    "--out workdir/hopenet`"
)
# Where the paper's weights come from, and how to set them (the errors of a missing export say both).
WEIGHT_FILES = {
    "init_checkpoint": "torchvision's resnet50-0676ba61.pth (https://download.pytorch.org/models/resnet50-0676ba61.pth)",
    "teacher_checkpoint": "hopenet_robust_alpha1.pkl (the official OcclusionHPE models/models links, or Hopenet's)",
}
WEIGHT_HINTS = {"init_checkpoint": INIT_HINT, "teacher_checkpoint": TEACHER_HINT}


def require_init(cfg: Config, needs_teacher: bool) -> Config:
    """A sweep's weight requirement, checked before any data is touched: with a frozen stem
    (``lr_mult_stem == 0``) a sweep that trains from ImageNet weights (``needs_teacher=False``, the alpha
    sweep) needs ``init_checkpoint``; one that needs a teacher (beta, severity) needs
    ``teacher_checkpoint`` or ``init_checkpoint`` (to train the teacher). Returns ``cfg``."""
    if cfg.lr_mult_stem != 0:
        return cfg
    if needs_teacher and not (cfg.teacher_checkpoint or cfg.init_checkpoint):
        raise ValueError(
            f"invalid config: this sweep needs a teacher (lr_mult_stem=0 freezes the stem): set "
            f"{TEACHER_HINT} (the pretrained teacher), or {INIT_HINT} to train one"
        )
    if not needs_teacher and not cfg.init_checkpoint:
        raise ValueError(
            f"invalid config: this sweep trains from init_checkpoint (lr_mult_stem=0 freezes the stem): set {INIT_HINT}"
        )
    return cfg


MAX_BATCH_SIZE = 16384  # a bound on the global batch: beyond it, a typo (and an out-of-memory crash)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def unknown_field_error(name: str, known) -> ValueError:
    """``unknown config field 'batchsize'; did you mean 'batch_size'?`` (difflib's closest names)."""
    close = difflib.get_close_matches(name, list(known), n=2)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else "; see --help for the fields"
    return ValueError(f"unknown config field {name!r}{hint}")


def _check_values(cfg: Config) -> None:
    """Ranges and types of the numeric fields (one ``invalid config:`` error naming the field)."""
    is_int = _is_int

    checks = [
        (
            is_int(cfg.checkpoint_every_steps) and cfg.checkpoint_every_steps > 0,
            f"checkpoint_every_steps must be a positive integer, got {cfg.checkpoint_every_steps!r}",
        ),
        (
            is_int(cfg.log_every_steps) and cfg.log_every_steps > 0,
            f"log_every_steps must be a positive integer, got {cfg.log_every_steps!r}",
        ),
        (
            is_int(cfg.keep_checkpoints) and cfg.keep_checkpoints > 0,
            f"keep_checkpoints must be a positive integer, got {cfg.keep_checkpoints!r}",
        ),
        (is_int(cfg.epochs), f"epochs must be an integer, got {cfg.epochs!r}"),
        (
            is_int(cfg.seed) and 0 <= cfg.seed < 2**32,
            f"seed must be an integer in [0, 2**32), got {cfg.seed!r}",
        ),
        (
            cfg.student_epochs is None or (is_int(cfg.student_epochs) and cfg.student_epochs > 0),
            f"student_epochs must be a positive integer or None, got {cfg.student_epochs!r}",
        ),
        (
            cfg.pretrain_epochs is None or (is_int(cfg.pretrain_epochs) and cfg.pretrain_epochs > 0),
            f"pretrain_epochs must be a positive integer or None, got {cfg.pretrain_epochs!r}",
        ),
        (
            cfg.student_train_examples is None
            or (is_int(cfg.student_train_examples) and cfg.student_train_examples > 0),
            f"student_train_examples must be a positive integer or None, got {cfg.student_train_examples!r}",
        ),
        (
            is_int(cfg.train_holdout) and cfg.train_holdout >= 0,
            f"train_holdout must be an integer >= 0, got {cfg.train_holdout!r}",
        ),
        (
            is_int(cfg.plateau_checks) and cfg.plateau_checks >= 0,
            f"plateau_checks must be an integer >= 0, got {cfg.plateau_checks!r}",
        ),
        (
            cfg.plateau_checks == 0 or (cfg.train_holdout > 0 and cfg.eval_every_epochs > 0),
            "plateau_checks needs a validation set and a schedule: train_holdout > 0 and eval_every_epochs > 0, got "
            f"train_holdout={cfg.train_holdout!r}, eval_every_epochs={cfg.eval_every_epochs!r}",
        ),
        (
            cfg.student_lr_schedule in (None, "constant", "cosine"),
            f"student_lr_schedule must be None, 'constant' or 'cosine', got {cfg.student_lr_schedule!r}",
        ),
        (
            isinstance(cfg.plateau_tol, (int, float)) and 0 <= cfg.plateau_tol < 1,
            f"plateau_tol must be in [0, 1), got {cfg.plateau_tol!r}",
        ),
        (
            cfg.max_steps is None or (is_int(cfg.max_steps) and cfg.max_steps >= 0),
            f"max_steps must be an integer >= 0 (0: evaluate the initial weights) or None, got {cfg.max_steps!r}",
        ),
        (
            cfg.max_train_examples is None or (is_int(cfg.max_train_examples) and cfg.max_train_examples > 0),
            f"max_train_examples must be a positive integer or None, got {cfg.max_train_examples!r}",
        ),
        (
            cfg.max_eval_examples is None or (is_int(cfg.max_eval_examples) and cfg.max_eval_examples > 0),
            f"max_eval_examples must be a positive integer or None, got {cfg.max_eval_examples!r}",
        ),
        (
            isinstance(cfg.flip_prob, (int, float)) and 0.0 <= cfg.flip_prob <= 1.0,
            f"flip_prob must be in [0, 1], got {cfg.flip_prob!r}",
        ),
        (
            isinstance(cfg.blur_prob, (int, float)) and 0.0 <= cfg.blur_prob <= 1.0,
            f"blur_prob must be in [0, 1], got {cfg.blur_prob!r}",
        ),
        (isinstance(cfg.lr, (int, float)) and math.isfinite(cfg.lr), f"lr must be finite, got {cfg.lr!r}"),
        (
            cfg.student_lr is None
            or (isinstance(cfg.student_lr, (int, float)) and math.isfinite(cfg.student_lr) and cfg.student_lr > 0),
            f"student_lr must be a positive finite number or None, got {cfg.student_lr!r}",
        ),
        (
            is_int(cfg.num_threads) and cfg.num_threads >= 0,
            f"num_threads must be an integer >= 0, got {cfg.num_threads!r}",
        ),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(f"invalid config: {msg}")


# Settings of the LSR student only (stage 2): the teacher's config resets them, so they never retrain it.
# Reset to their defaults for the teacher and pretraining stages (hpe_jax.training.lsr.teacher_config): a
# student's data cap, holdout and stopping rule never retrain the teacher it starts from.
STUDENT_FIELDS = (
    "student_epochs",
    "student_lr",
    "student_lr_schedule",
    "student_bn_mode",
    "student_train_examples",
    "train_holdout",
    "plateau_checks",
    "plateau_tol",
)


PAPER, PAPER_RAW = "paper", "paper_raw"
PAPER_PRESETS = (PAPER, PAPER_RAW)  # ResNet-50 / 224 px on real faces: the frozen stem needs imported weights
# How paper_raw departs from the paper, in one line (its dry-run prints it).
RAW_DEPARTURE = (
    "paper_raw departs from the paper: it trains and evaluates on the raw datasets with occluders pasted here "
    "(not the official occluded folders) and Hopenet's face boxes (not the official pre-cropped faces); "
    "--preset paper reads the official release"
)


def _paper_official() -> Config:
    """The ``paper`` preset (see PRESETS)."""
    return Config(
        preset=PAPER,
        depth=50,
        image_size=224,
        batch_size=128,
        epochs=25,
        lr=1e-5,
        lr_mult_stem=0.0,
        bn_mode="hopenet",
        student_bn_mode="hopenet",
        student_epochs=None,
        student_lr=None,
        flip_prob=0.0,
        blur_prob=0.0,
        crop_geometry="keep_aspect",  # unused by the official sets (always the whole image)
        train_sets=("the300w_lp_occluded/official_occluded:train",),
        clean_train_set="the300w_lp_occluded/official:train",
        eval_sets=(
            "aflw2000_3d/official_occluded:test",
            "aflw2000_3d/official:test",
            "biwi_kinect/official_occluded:test",
            "biwi_kinect/official:test",
        ),
        log_every_steps=50,
        checkpoint_every_steps=1000,
    )


PRESETS: dict[str, Config] = {
    # What runs with no flags: the embedded synthetic world, ResNet-18 at 32 px, on a 2-core CPU: one
    # shared pretraining stage (4 epochs on the clean set), then 1 epoch per alpha cell and 2 per beta
    # student (every cell the same budget: doubling it moves no cell by 5%, docs/results.md), cosine
    # schedules. Occluders cover 58% of the face on average (occluded_heavy): at the lighter `occluded`
    # (30%) no beta differs measurably from beta = 0 (docs/results.md). The latent target is the frozen
    # teacher on the clean twin under the student's own augmented crop (teacher_mode="online"): measured
    # better than the store's fixed evaluation crop in every beta > 0 cell (docs/results.md).
    "default": Config(
        image_size=32,
        lr_schedule="cosine",
        pretrain_epochs=4,
        epochs=1,
        student_epochs=2,
        teacher_mode="online",
        eval_every_epochs=1,
        train_sets=("synthetic_heads/occluded_heavy:train",),
        eval_sets=("synthetic_heads/occluded_heavy:test", "synthetic_heads/clean:test"),
    ),
    # Seconds-scale runs for tests and CI (evaluated after every epoch, as the default: at 1 epoch that
    # evaluation is the final one, so it costs nothing).
    "smoke": Config(
        preset="smoke",
        image_size=32,
        batch_size=16,
        epochs=1,
        student_epochs=1,
        log_every_steps=4,
        checkpoint_every_steps=4,
        eval_every_epochs=1,
        train_sets=("synthetic_heads/occluded_smoke:train",),
        clean_train_set="synthetic_heads/clean_smoke:train",
        eval_sets=("synthetic_heads/occluded_smoke:test", "synthetic_heads/clean_smoke:test"),
    ),
    # The paper, on the paper's data: the official OcclusionHPE release (its pre-cropped 300W-LP, AFLW2000
    # and BIWI folders, docs/official_release.md). ResNet-50, 224 px, Adam 1e-5 with Hopenet's parameter
    # groups and BatchNorm modes, 25 epochs of batch 128, alpha 2, trained on the occluded 300W-LP folder
    # as Train_Latent.py trains: Resize(240) + RandomCrop(224) of the whole image, no flip, no blur (the
    # official sets always use the whole image: hpe_jax.data.crops.OFFICIAL_RULES). Evaluated as the
    # notebooks evaluate: AFLW2000 Resize(260) + CenterCrop(224), BIWI 01-05 Resize(224) + CenterCrop(224).
    # The students' latent targets: teacher_store= the official Xi (hpe_jax.training.teacher import-official), else
    # the teacher's latents of the clean folder. Needs the official folders, an imported teacher_checkpoint
    # (or init_checkpoint: the frozen stem needs weights) and a GPU.
    PAPER: _paper_official(),
    # The paper's protocol on the raw datasets, for users who have only those: occluders pasted here from
    # an occluder library where they were recorded (``occluded_recorded``), Hopenet's crops with their
    # aspect kept (``keep_aspect``: Scale(240) + RandomCrop(224) / Scale(224) + CenterCrop(224)) and, on
    # AFLW2000, Hopenet's own box (``*_hopenet_box``); flips and blur as Hopenet's train_hopenet.py (the
    # beta and severity sweeps turn them off, as Train_Latent.py). Not the paper's data: RAW_DEPARTURE.
    PAPER_RAW: _paper_official().replace(
        preset=PAPER_RAW,
        flip_prob=0.5,
        blur_prob=0.05,
        crop_geometry="keep_aspect",
        train_sets=("the300w_lp_occluded/occluded_recorded:train",),
        clean_train_set="the300w_lp_occluded/clean:train",
        eval_sets=(
            "aflw2000_3d/occluded_recorded_hopenet_box:test",
            "aflw2000_3d/clean_hopenet_box:test",
            "biwi_kinect/occluded_recorded:test_01_05",
            "biwi_kinect/clean:test_01_05",
        ),
    ),
}


def get_config(preset: str = "default", **overrides) -> Config:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    return PRESETS[preset].replace(**overrides).validate()
