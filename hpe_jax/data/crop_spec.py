"""How faces are cropped, as data (:class:`CropSpec`; the crops themselves: :mod:`hpe_jax.data.crops`):
importable without OpenCV or Pillow, so the configs and every ``--help`` load neither."""

from __future__ import annotations

import dataclasses

TRAIN_MARGINS = (0.6, 2.0, 0.6, 0.6)  # x_min, y_min, x_max, y_max multipliers of k


EVAL_MARGINS = (2.0, 2.0, 2.0, 0.6)


GEOMETRIES = ("squash", "keep_aspect", "whole_image")


HOPENET_TRAIN_RESIZE = 240 / 224  # Scale(240) before RandomCrop(224), as a multiple of the input side


@dataclasses.dataclass(frozen=True)
class CropSpec:
    """How faces are cropped; every field documented once here.

    image_size: side of the square model input in pixels (64 default preset, 224 paper).
    train_k: range [lo, hi) of Hopenet's loosening factor k during training.
    train_margins: multipliers of k for x_min, y_min, x_max, y_max during training.
    eval_k: fixed k at evaluation.
    eval_margins: multipliers of k for evaluation (Hopenet's AFLW2000 rule by default).
    eval_square: evaluate on the central square of the loosened box (no squashing; Hopenet's
        Scale + CenterCrop) instead of the whole box resized to a square.
    flip_prob: probability of a horizontal flip in training (yaw, roll negated).
    blur_prob: probability of a mild blur in training (Hopenet: 0.05, PIL BLUR).
    shift: maximum random translation in training, as a fraction of the crop size (16 / 240); squash only.
    geometry: ``"squash"``, ``"keep_aspect"`` or ``"whole_image"`` (module docstring).
    train_resize: keep_aspect / whole_image: the shorter side ``Scale`` / ``Resize`` gives before the
        RandomCrop, as a multiple of ``image_size`` (240 / 224: Hopenet's and Train_Latent.py's 240).
    eval_resize: the same before the CenterCrop at evaluation (1: Hopenet's Scale(224); the official
        AFLW2000 sets: 260 / 224).
    """

    image_size: int = 64
    train_k: tuple[float, float] = (0.2, 0.4)
    train_margins: tuple[float, float, float, float] = TRAIN_MARGINS
    eval_k: float = 0.2
    eval_margins: tuple[float, float, float, float] = EVAL_MARGINS
    eval_square: bool = False
    flip_prob: float = 0.5
    blur_prob: float = 0.05
    shift: float = 16.0 / 240.0
    geometry: str = "squash"
    train_resize: float = HOPENET_TRAIN_RESIZE
    eval_resize: float = 1.0

    def __post_init__(self):
        if self.geometry not in GEOMETRIES:
            raise ValueError(f"crop geometry must be one of {GEOMETRIES}, got {self.geometry!r}")
        for name in ("train_resize", "eval_resize"):
            if not getattr(self, name) >= 1.0:
                raise ValueError(
                    f"{name} must be >= 1 (the crop is cut from the resized image), got {getattr(self, name)!r}"
                )

    def resize_side(self, scale: float) -> int:
        """The shorter side ``Resize`` gives, ``scale`` times ``image_size`` (260 for 260 / 224 at 224 px)."""
        return int(round(scale * self.image_size))


# The official pre-cropped sets of OcclusionHPE (configs ``official``, ``official_occluded``,
# ``official_spoon_level_<k>``): the whole image, with the official transforms, whatever the preset.
OFFICIAL_FAMILY = "official"
