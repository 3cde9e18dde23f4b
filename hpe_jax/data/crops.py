"""Face crops: Hopenet's loosened landmark box for training, fixed per-dataset boxes for evaluation.

Hopenet (``datasets.py``) loosens the landmark bounding box with k ~ U[0.2, 0.4) and asymmetric margins
(much more room above the landmarks, for the forehead the 68 points do not cover)::

    x_min -= 0.6 * k * |x_max - x_min|
    y_min -= 2.0 * k * |y_max - y_min|
    x_max += 0.6 * k * |x_max - x_min|      # uses the already-moved x_min, as in Hopenet
    y_max += 0.6 * k * |y_max - y_min|      # likewise

and for AFLW2000 evaluation uses k = 0.2 with margins (2, 2, 2, 0.6). Both are reproduced exactly,
including the sequential updates. The crop is then resized straight to a square (Hopenet resizes the
shorter side to 240 and random-crops 224; here the random crop becomes a random shift of up to
``shift`` of the crop size, and aspect ratio is not kept — documented deviations). Pixels outside the
image are black, as PIL's ``crop`` gives.

BIWI is evaluated with Hopenet's BIWI rule (``datasets.BIWI``: k = 0.35, margins 0.6 / 1 / 0.6 / 0.6
around a face box) and with its test transform ``Scale(224)`` + ``CenterCrop(224)``: the central square
of the loosened box, side = its shorter side, so the aspect ratio is kept (:data:`DATASET_EVAL_RULES`,
chosen by dataset name with :func:`eval_spec_for`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import cv2
import numpy as np

TRAIN_MARGINS = (0.6, 2.0, 0.6, 0.6)  # x_min, y_min, x_max, y_max multipliers of k
EVAL_MARGINS = (2.0, 2.0, 2.0, 0.6)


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
    shift: maximum random translation in training, as a fraction of the crop size (16 / 240).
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


def loosen_box(box, k: float, margins=TRAIN_MARGINS) -> np.ndarray:
    """Hopenet's sequential loosening of a landmark box (see module docstring)."""
    x_min, y_min, x_max, y_max = (float(v) for v in box)
    mx0, my0, mx1, my1 = margins
    x_min -= mx0 * k * abs(x_max - x_min)
    y_min -= my0 * k * abs(y_max - y_min)
    x_max += mx1 * k * abs(x_max - x_min)
    y_max += my1 * k * abs(y_max - y_min)
    return np.array([x_min, y_min, x_max, y_max], np.float64)


def crop_resize(image: np.ndarray, box, size: int, flip: bool = False) -> np.ndarray:
    """Crop ``box`` (x0, y0, x1, y1; may leave the image) and resize to ``size`` x ``size`` in one warp."""
    x0, y0, x1, y1 = (float(v) for v in box)
    sx = size / max(x1 - x0, 1e-6)
    sy = size / max(y1 - y0, 1e-6)
    m = np.array([[sx, 0.0, -x0 * sx], [0.0, sy, -y0 * sy]], np.float64)
    interp = cv2.INTER_AREA if min(sx, sy) < 1.0 else cv2.INTER_LINEAR
    out = cv2.warpAffine(image, m, (size, size), flags=interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.ascontiguousarray(out[:, ::-1]) if flip else out


# Per-dataset evaluation rules (CropSpec fields), keyed by builder name.
BIWI_EVAL = {"eval_k": 0.35, "eval_margins": (0.6, 1.0, 0.6, 0.6), "eval_square": True}
DATASET_EVAL_RULES = {"biwi_kinect": BIWI_EVAL}


def eval_spec_for(source_name: str, spec: CropSpec) -> CropSpec:
    """``spec`` with the evaluation rule of the dataset named ``source_name`` (``builder/config:split``,
    parts joined by ``+``) when all its parts come from one builder that has a rule."""
    builders = {part.split("/", 1)[0] for part in str(source_name).split("+")}
    rule = DATASET_EVAL_RULES.get(builders.pop()) if len(builders) == 1 else None
    return dataclasses.replace(spec, **rule) if rule else spec


def centre_square(box) -> np.ndarray:
    """The central square of ``box`` (x0, y0, x1, y1), side = its shorter side."""
    x0, y0, x1, y1 = (float(v) for v in box)
    half = min(x1 - x0, y1 - y0) / 2
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return np.array([cx - half, cy - half, cx + half, cy + half], np.float64)


def eval_box(face_box, spec: CropSpec) -> np.ndarray:
    """The region the evaluation crop shows."""
    box = loosen_box(face_box, spec.eval_k, spec.eval_margins)
    return centre_square(box) if spec.eval_square else box


def eval_crop(image: np.ndarray, face_box, spec: CropSpec) -> np.ndarray:
    """The fixed evaluation crop."""
    return crop_resize(image, eval_box(face_box, spec), spec.image_size)


class TrainDraw(NamedTuple):
    """The random choices of one training crop (drawn once, applied to an image and its clean twin)."""

    k: float  # Hopenet's loosening factor
    shift: tuple[float, float]  # translation as fractions of the loosened box's width and height
    flip: bool
    blur: bool


def draw_train_crop(rng: np.random.Generator, spec: CropSpec) -> TrainDraw:
    """The random choices of one training crop, in a fixed order (k, shift, flip, blur)."""
    k = float(rng.uniform(*spec.train_k))
    dx, dy = rng.uniform(-spec.shift, spec.shift, size=2)
    flip = bool(rng.random() < spec.flip_prob)
    blur = bool(rng.random() < spec.blur_prob)
    return TrainDraw(k, (float(dx), float(dy)), flip, blur)


def apply_train_crop(image: np.ndarray, face_box, angles, draw: TrainDraw, spec: CropSpec):
    """The crop ``draw`` describes; returns ``(crop, angles)`` with angles flipped when the image is."""
    box = loosen_box(face_box, draw.k, spec.train_margins)
    w, h = box[2] - box[0], box[3] - box[1]
    dx, dy = draw.shift[0] * w, draw.shift[1] * h
    box = box + np.array([dx, dy, dx, dy])
    crop = crop_resize(image, box, spec.image_size, flip=draw.flip)
    if draw.blur:
        crop = cv2.GaussianBlur(crop, (3, 3), 0)
    angles = np.asarray(angles, np.float32).copy()
    if draw.flip:
        angles[0], angles[2] = -angles[0], -angles[2]
    return crop, angles


def train_crop(image: np.ndarray, face_box, angles, rng: np.random.Generator, spec: CropSpec):
    """Random Hopenet-style crop; returns ``(crop, angles)`` with angles flipped when the image is."""
    return apply_train_crop(image, face_box, angles, draw_train_crop(rng, spec), spec)


def project_points(points, box, size: int, flip: bool = False) -> np.ndarray:
    """Where image points land in a crop made by :func:`crop_resize` (for tests and drawing)."""
    p = np.asarray(points, np.float64)
    x0, y0, x1, y1 = box
    u = (p[:, 0] - x0) * size / (x1 - x0)
    v = (p[:, 1] - y0) * size / (y1 - y0)
    if flip:  # column j of the crop becomes column size - 1 - j
        u = size - 1 - u
    return np.stack([u, v], axis=1)
