"""Experiment configuration as code: one frozen dataclass, named presets, ``key=value`` overrides.

Every field is documented once, here. A sweep is a preset plus a list of overrides per cell
(:mod:`experiments.grid`); the resolved config is saved with every result.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from hpe_jax.core.arch import RESNET, Arch
from hpe_jax.core.names import PAPER_IMAGE_SIZE
from hpe_jax.data.crop_spec import CropSpec
from hpe_jax.data.occluder_source import check_paper_occluders
from hpe_jax.training.config_checks import INIT_HINT, TEACHER_HINT, check_config, unknown_field_error


def doc(default, text: str):
    """A config field's default and its one-line doc, carried by the field (``--help`` lists them)."""
    return dataclasses.field(default=default, metadata={"doc": text})


# Config field -> the CropSpec field it sets (the config keeps its historical names: keys, --set, results).
CROP_FIELDS = {
    "image_size": "image_size",
    "train_k": "train_k",
    "eval_k": "eval_k",
    "flip_prob": "flip_prob",
    "blur_prob": "blur_prob",
    "shift": "shift",
    "crop_geometry": "geometry",
    "train_crop_scale": "train_scale",
    "eval_resize": "eval_resize",
    "eval_box": "eval_box",
}


def crop_field(name: str, note: str = ""):
    """A crop field of the config: :class:`CropSpec`'s default and doc for its field ``name`` (one declaration)."""
    f = CropSpec.__dataclass_fields__[name]
    return doc(f.default, f.metadata["doc"] + (f"; {note}" if note else ""))


@dataclasses.dataclass(frozen=True)
class Config:
    # --- identity -------------------------------------------------------------------------------
    preset: str = doc("default", "name of the preset this config was derived from")
    seed: int = doc(0, "model init, data order and augmentation")

    # --- model ----------------------------------------------------------------------------------
    backbone: str = doc(
        "resnet",
        '"resnet" (a ResNet of depth) or a RepVGG variant, "RepVGG-A0" ... "RepVGG-B1g2" (6DRepNet\'s; '
        "hpe_jax.core.arch.REPVGG_VARIANTS)",
    )
    depth: int = doc(18, "ResNet depth: 18, 34 or 50 (paper: 50; unused by a RepVGG)")
    head: str = doc(
        "bins",
        '"bins" (Hopenet\'s three 66-bin heads, CE + alpha * MSE) or "6d" (6DRepNet\'s 6 numbers made a rotation by '
        "Gram-Schmidt, the geodesic loss; alpha unused)",
    )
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
    # The crop fields: CropSpec's defaults and docs, declared once there (CROP_FIELDS).
    image_size: int = crop_field("image_size")
    train_k: tuple[float, float] = crop_field("train_k")
    eval_k: float = crop_field("eval_k")
    flip_prob: float = crop_field("flip_prob")
    blur_prob: float = crop_field("blur_prob")
    shift: float = crop_field("shift")
    crop_geometry: str = crop_field("geometry", "a config takes squash or keep_aspect")
    train_crop_scale: tuple[float, float] | None = crop_field("train_scale")
    eval_resize: float = crop_field("eval_resize")
    eval_box: str = crop_field("eval_box", "recorded in the export")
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
        '"constant"; "cosine": linear warm-up to lr, cosine decay to 0 at the run\'s last step; "multistep": lr times '
        "lr_decay after each epoch of lr_milestones (6DRepNet's MultiStepLR); every group keeps its multiplier",
    )
    lr_milestones: tuple[int, ...] = doc((10, 20), "multistep: the epochs after which the lr is multiplied by lr_decay")
    lr_decay: float = doc(0.5, "multistep: the factor at each milestone")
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
        '(hpe-extract-occluders) or "synthetic" (the embedded default library); a command fills it from --set, '
        "else $HPE_OCCLUDER_LIBRARY; None: the synthetic library, unasked (refused by the paper preset)",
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
        """The crops of this config (:data:`CROP_FIELDS`); a bad field raises CropSpec's error naming it."""
        values = {spec: getattr(self, field) for field, spec in CROP_FIELDS.items()}
        return CropSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    def arch(self) -> Arch:
        """The network this config trains (:class:`hpe_jax.core.arch.Arch`; a RepVGG in its training form)."""
        return Arch(self.backbone, self.depth if self.backbone == RESNET else None, self.head)

    def validate(self) -> Config:
        """``self`` when every field is in range and the fields agree; else one ``invalid config:`` error naming
        the field (:func:`hpe_jax.training.config_checks.check_config`)."""
        check_config(self)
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


# Where the paper's weights come from, and how to set them (the errors of a missing export say both).
WEIGHT_FILES = {
    "init_checkpoint": "torchvision's resnet50-0676ba61.pth (https://download.pytorch.org/models/resnet50-0676ba61.pth)",
    "teacher_checkpoint": "hopenet_robust_alpha1.pkl (the official OcclusionHPE models/models links, or Hopenet's)",
}
WEIGHT_HINTS = {"init_checkpoint": INIT_HINT, "teacher_checkpoint": TEACHER_HINT}


def require_init(cfg: Config, needs_teacher: bool) -> Config:
    """See :func:`_require_init`; the ``sixdrepnet`` preset starts from the ImageNet RepVGG-B1g2, as train.py
    (``pretrained=True``): it needs ``init_checkpoint`` whatever its stem does."""
    if cfg.preset == SIXDREPNET and not cfg.init_checkpoint:
        raise ValueError(
            f"invalid config: the sixdrepnet preset trains from ImageNet weights: set {SIXDREPNET_INIT_HINT}"
        )
    return _require_init(cfg, needs_teacher)


def _require_init(cfg: Config, needs_teacher: bool) -> Config:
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
SIXDREPNET = "sixdrepnet"
SIXDREPNET_INIT_HINT = (
    "init_checkpoint=workdir/repvgg_b1g2 after `python -m hpe_jax.pretrained import RepVGG-B1g2-train.pth "
    "--out workdir/repvgg_b1g2` (6DRepNet's README links the file)"
)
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
        image_size=PAPER_IMAGE_SIZE,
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


# 6DRepNet as its authors train and test it (thohemp/6DRepNet: train.py, test.py, datasets.py), on the raw
# 300W-LP and AFLW2000: RepVGG-B1g2 from its ImageNet weights, the 6D head and the geodesic loss; Adam at 1e-4
# on every parameter alike, batch 80, 80 epochs (train.py's defaults; its MultiStepLR [10, 20] x 0.5 is off
# unless --scheduler True: lr_schedule=multistep), BatchNorm in train mode; Hopenet's box with k in
# [0.2, 0.4), flip 0.5, blur 0.05, RandomResizedCrop(224, scale=(0.8, 1)); evaluated on AFLW2000 with Hopenet's
# box of every pt2d entry (the *_hopenet_box config) at k = 0.2, Resize(256) + CenterCrop(224), the deploy form.
# experiments.sixdrepnet runs it; its dry-run marks what neither the code nor the paper fixes.
PRESETS[SIXDREPNET] = Config(
    preset=SIXDREPNET,
    backbone="RepVGG-B1g2",
    head="6d",
    image_size=PAPER_IMAGE_SIZE,
    batch_size=80,
    epochs=80,
    lr=1e-4,
    lr_mult_stem=1.0,
    lr_mult_stages=1.0,
    lr_mult_heads=1.0,
    bn_mode="train",
    crop_geometry="keep_aspect",
    train_k=(0.2, 0.4),
    flip_prob=0.5,
    blur_prob=0.05,
    train_crop_scale=(0.8, 1.0),
    eval_k=0.2,
    eval_resize=256 / 224,
    eval_box="all_pt2d",
    train_sets=("the300w_lp_occluded/clean:train",),
    clean_train_set="the300w_lp_occluded/clean:train",
    eval_sets=("aflw2000_3d/clean_hopenet_box:test",),
    log_every_steps=50,
    checkpoint_every_steps=1000,
)


def get_config(preset: str = "default", **overrides) -> Config:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    return PRESETS[preset].replace(**overrides).validate()
