"""Experiment configuration as code: one frozen dataclass, named presets, ``key=value`` overrides.

Every field is documented once, here. A sweep is a preset plus a list of overrides per cell
(:mod:`experiments.grid`); the resolved config is saved with every result.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from hpe_jax.data.crops import CropSpec


@dataclasses.dataclass(frozen=True)
class Config:
    # --- identity -------------------------------------------------------------------------------
    preset: str = "default"  # name of the preset this config was derived from
    seed: int = 0  # model init, data order and augmentation

    # --- model ----------------------------------------------------------------------------------
    depth: int = 18  # ResNet depth: 18, 34 or 50 (paper: 50)
    conv_path: str = "auto"  # "auto" (hybrid on CPU, lax elsewhere), "hybrid", "lax" or "im2col"
    dtype: str = "float32"  # compute dtype: "float32" or "bfloat16" (params stay float32)
    angle_mode: str = "centre"  # expected-angle formula: "centre" (paper) or "hopenet" (left edges)
    bn_mode: str = "train"  # BatchNorm in training: "train" (batch stats, running stats updated) or
    #                         "frozen" (running stats used and kept, as a BN left in eval mode)

    # --- data -----------------------------------------------------------------------------------
    data_dir: str | None = None  # TFDS data dir (default: $HPE_DATA_DIR or <repo>/workdir/tfds)
    train_sets: tuple[str, ...] = ("synthetic_heads/occluded:train",)  # concatenated training sets
    clean_train_set: str = "synthetic_heads/clean:train"  # clean twins (teacher stage, teacher store)
    eval_sets: tuple[str, ...] = ("synthetic_heads/occluded:test", "synthetic_heads/clean:test")
    max_train_examples: int | None = None  # cap per training set (smoke runs)
    max_eval_examples: int | None = None  # cap per evaluation set
    image_size: int = 48  # model input side in pixels (paper: 224)
    train_k: tuple[float, float] = (0.2, 0.4)  # Hopenet's loosening factor range in training
    eval_k: float = 0.2  # fixed loosening factor at evaluation
    flip_prob: float = 0.5  # horizontal flip probability in training
    blur_prob: float = 0.05  # blur probability in training
    shift: float = 16.0 / 240.0  # max random shift in training, fraction of crop size
    num_threads: int = 0  # input-pipeline threads (0: all cores)

    # --- optimisation ---------------------------------------------------------------------------
    batch_size: int = 32  # global batch (split over devices)
    epochs: int = 4  # passes over the training data
    student_epochs: int | None = 2  # epochs of the LSR student (stage 2); None: same as epochs
    student_lr: float | None = 1e-4  # lr of the LSR student (fine-tuning the teacher); None: same as lr
    student_bn_mode: str = "frozen"  # BatchNorm of the student: the store's latents are the teacher's in
    #                                  eval mode, so a "frozen" student regresses the very latent it
    #                                  produces at test time; "train" matches batch-stat latents instead
    max_steps: int | None = None  # stop early after this many steps (tests)
    lr: float = 3e-4  # Adam learning rate of the residual stages (paper: 1e-5 from pretrained)
    lr_mult_stem: float = 1.0  # multiplier for conv1/bn1 (Hopenet, from ImageNet weights: 0 = frozen;
    #                            1 here because the synthetic presets train from scratch)
    lr_mult_stages: float = 1.0  # multiplier for layer1..layer4
    lr_mult_heads: float = 5.0  # multiplier for fc_yaw/fc_pitch/fc_roll (Hopenet: 5)
    lr_schedule: str = "constant"  # "constant", or "cosine": linear warm-up to lr, cosine decay to 0
    #                                at the run's last step (every group keeps its multiplier)
    warmup_frac: float = 0.05  # cosine: fraction of the run's steps spent warming up from 0
    alpha: float = 2.0  # regression weight in the multi-loss (paper's best: 2)
    beta: float = 0.0  # latent-loss weight: (1 - beta) * pose + beta * latent (0: no latent loss)

    # --- teacher / student ----------------------------------------------------------------------
    init_checkpoint: str | None = None  # initialise from this model export (student from teacher)
    teacher_store: str | None = None  # teacher-latent store dir (latent loss, store mode)
    teacher_mode: str = "store"  # "store" (precomputed latents) or "online" (frozen teacher in step)

    # --- bookkeeping ----------------------------------------------------------------------------
    log_every_steps: int = 20  # metrics.jsonl / progress-bar refresh interval
    checkpoint_every_steps: int = 200  # periodic checkpoint interval (plus end of every epoch)
    keep_checkpoints: int = 2  # periodic checkpoints kept for resume
    best_metric: str | None = None  # keep the best checkpoint by this eval metric, e.g. "mean"
    eval_every_epochs: int = 0  # evaluate on eval_sets every N epochs during training (0: end only)

    def crop_spec(self) -> CropSpec:
        return CropSpec(
            image_size=self.image_size, train_k=tuple(self.train_k), eval_k=self.eval_k,
            flip_prob=self.flip_prob, blur_prob=self.blur_prob, shift=self.shift,
        )

    def validate(self) -> "Config":
        from hpe_jax.bins import EXPECTATION_MODES
        from hpe_jax.losses import check_alpha, check_beta
        from hpe_jax.model import CONV_PATHS, DEPTHS, DTYPES

        check_alpha(self.alpha)
        check_beta(self.beta)
        checks = [
            (self.depth in DEPTHS, f"depth must be one of {sorted(DEPTHS)}, got {self.depth!r}"),
            (self.conv_path in CONV_PATHS, f"conv_path must be one of {CONV_PATHS}, got {self.conv_path!r}"),
            (self.dtype in DTYPES, f"dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}"),
            (self.angle_mode in EXPECTATION_MODES, f"angle_mode must be one of {EXPECTATION_MODES}, got {self.angle_mode!r}"),
            (self.bn_mode in ("train", "frozen"), f"bn_mode must be 'train' or 'frozen', got {self.bn_mode!r}"),
            (self.student_bn_mode in ("train", "frozen"), f"student_bn_mode must be 'train' or 'frozen', got {self.student_bn_mode!r}"),
            (self.teacher_mode in ("store", "online"), f"teacher_mode must be 'store' or 'online', got {self.teacher_mode!r}"),
            (self.batch_size > 0, f"batch_size must be positive, got {self.batch_size}"),
            (self.epochs > 0, f"epochs must be positive, got {self.epochs}"),
            (self.lr > 0, f"lr must be positive, got {self.lr}"),
            (self.image_size >= 32, f"image_size must be >= 32, got {self.image_size}"),
            (len(self.train_sets) > 0, "train_sets is empty"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"invalid config: {msg}")
        return self

    def replace(self, **overrides) -> "Config":
        unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ValueError(f"unknown config field(s) {unknown}; see hpe_jax/configs.py")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        names = {f.name: f for f in dataclasses.fields(cls)}
        kw = {}
        for k, v in d.items():
            if k not in names:
                raise ValueError(f"unknown config field {k!r}")
            kw[k] = tuple(v) if isinstance(v, list) else v
        return cls(**kw)


PRESETS: dict[str, Config] = {
    # What runs with no flags: the embedded synthetic world, ResNet-18 at 64 px, on a 2-core CPU.
    "default": Config(),
    # Seconds-scale runs for tests and CI.
    "smoke": Config(
        preset="smoke", image_size=32, batch_size=16, epochs=1, student_epochs=1, log_every_steps=4,
        checkpoint_every_steps=4,
        train_sets=("synthetic_heads/occluded_smoke:train",), clean_train_set="synthetic_heads/clean_smoke:train",
        eval_sets=("synthetic_heads/occluded_smoke:test", "synthetic_heads/clean_smoke:test"),
    ),
    # The paper: ResNet-50, 224 px, 300W-LP (occluded) -> AFLW2000-3D and BIWI, Adam 1e-5 with
    # Hopenet's parameter groups, 25 epochs of batch 128. Needs the manually downloaded datasets and a GPU.
    "paper": Config(
        preset="paper", depth=50, image_size=224, batch_size=128, epochs=25, lr=1e-5, lr_mult_stem=0.0,
        student_epochs=None, student_lr=None,
        train_sets=("the300w_lp_occluded/occluded:train",), clean_train_set="the300w_lp_occluded/clean:train",
        eval_sets=("aflw2000_3d/occluded:test", "aflw2000_3d/clean:test", "biwi_kinect/occluded:test", "biwi_kinect/clean:test"),
        log_every_steps=50, checkpoint_every_steps=1000,
    ),
}


def get_config(preset: str = "default", **overrides) -> Config:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    return PRESETS[preset].replace(**overrides).validate()


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """``["alpha=2", "train_sets=a/b:train,c/d:train"]`` -> typed overrides (types from Config)."""
    fields = {f.name: f for f in dataclasses.fields(Config)}
    out: dict[str, Any] = {}
    for p in pairs:
        if "=" not in p:
            raise ValueError(f"override {p!r} must be key=value")
        k, v = p.split("=", 1)
        if k not in fields:
            raise ValueError(f"unknown config field {k!r}; see hpe_jax/configs.py")
        default = getattr(Config(), k)
        out[k] = _coerce(v, default, k)
    return out


def _coerce(v: str, default, key):
    if v.lower() in ("none", "null"):
        return None
    if isinstance(default, bool):
        return v.lower() in ("1", "true", "yes")
    if isinstance(default, tuple):
        parts = [x for x in v.split(",") if x]
        if default and isinstance(default[0], float):
            return tuple(float(x) for x in parts)
        return tuple(parts)
    if isinstance(default, int) and not isinstance(default, bool):
        return int(v)
    if isinstance(default, float):
        return float(v)
    if default is None:  # Optional fields: int if it looks like one, else the string
        try:
            return int(v)
        except ValueError:
            return v
    return v
