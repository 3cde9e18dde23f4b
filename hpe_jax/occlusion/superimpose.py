"""Paste occluder cut-outs onto face images (the paper's synthetic occlusion), shared by all builders.

Scale: the occluder is resized so its longer side is ``rel_scale`` x the face box's longer side, then
rotated by ``angle_deg`` (counter-clockwise in the image) about its centre, centred at
``face_box origin + centre_rel * (box w, box h)``, and alpha-composited (premultiplied, so resized
edges do not darken). ``occluder_mask`` is where the composited alpha is >= 0.5.

Occluded fraction = covered face pixels / face pixels, the face being the renderer's face mask when
given (synthetic data), else the ellipse inscribed in the face box: a documented proxy for real data,
whose face boxes come from landmarks.

Placement (:data:`PLACEMENTS`): ``"random"`` draws the scale, centre and angle above per example;
``"recorded"`` is the official ``Synthetic_Occlusion_Generator.m``: the occluder stays where it was
recorded relative to the face. The recording's face-box region (the occluder's pixels inside the
recorded face box, zeros elsewhere) is scaled onto the target's face box (x and y separately, as
the official ``imresize`` to the target crop), using one recorded frame (one library occluder) per
image, drawn deterministically from the example id. It needs a library cut by
:mod:`hpe_jax.occlusion.extract`, whose occluders carry ``meta["face_box"]`` and ``meta["crop_box"]``.

Severity study (paper Fig. 7): ``spoon_level_k`` pastes a spoon at ``SPOON_LEVEL_SCALES[k - 1]``.
Mean % of face pixels covered, 300 synthetic test examples (96 px, default library): 3.3, 7.1, 11.1,
14.7, 17.9, 19.8 for levels 1..6 (the thin spoon saturates once it overhangs the face).
"""

from __future__ import annotations

import dataclasses
import hashlib

import cv2
import numpy as np

from hpe_jax.occlusion.library import Occluder, OccluderLibrary

SPOON_LEVEL_SCALES: tuple[float, ...] = (0.4, 0.6, 0.8, 1.0, 1.25, 1.5)
# Where occluders are centred, relative to the face box: over the eyes / nose / mouth.
CENTRE_RANGE_X = (0.3, 0.7)
CENTRE_RANGE_Y = (0.35, 0.75)
ANGLE_RANGE = (-60.0, 60.0)
PLACEMENTS = ("random", "recorded")


@dataclasses.dataclass
class PasteResult:
    image: np.ndarray  # HxWx3 uint8 RGB, occluded
    occluder_mask: np.ndarray  # HxW bool, pixels covered by the occluder
    occluded_fraction: float  # covered face pixels / face pixels
    occluder_name: str


def _box(face_box) -> tuple[float, float, float, float]:
    b = np.asarray(face_box, np.float64).reshape(-1)
    if b.shape != (4,) or not np.all(np.isfinite(b)) or b[2] <= b[0] or b[3] <= b[1]:
        raise ValueError(f"face_box must be finite (x0, y0, x1, y1) with x0 < x1, y0 < y1, got {b.tolist()}")
    return tuple(float(v) for v in b)


def face_region(image_shape, face_box, face_mask=None) -> np.ndarray:
    """Boolean HxW face region: ``face_mask`` if given, else the ellipse inscribed in ``face_box``."""
    h, w = int(image_shape[0]), int(image_shape[1])
    if face_mask is not None:
        m = np.asarray(face_mask, bool)
        if m.shape != (h, w):
            raise ValueError(f"face_mask has shape {m.shape}, image is {h}x{w}")
        return m
    x0, y0, x1, y1 = _box(face_box)
    cx, cy, ax, ay = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
    xx = np.arange(w) + 0.5  # pixel centres
    yy = np.arange(h) + 0.5
    return ((xx[None, :] - cx) / ax) ** 2 + ((yy[:, None] - cy) / ay) ** 2 <= 1.0


def _transformed_rgba(occ: Occluder, target_long_side: float, angle_deg: float) -> np.ndarray:
    """Premultiplied float RGBA of the occluder, resized and rotated on a canvas that holds it whole."""
    rgba = np.asarray(occ.rgba)
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
        raise ValueError(f"occluder {occ.name!r}: rgba must be HxWx4 uint8, got {rgba.shape} {rgba.dtype}")
    a = rgba[..., 3:].astype(np.float32) / 255.0
    prem = np.concatenate([rgba[..., :3].astype(np.float32) * a, a], axis=2)
    h, w = rgba.shape[:2]
    s = target_long_side / max(h, w)
    # One affine warp (scale + rotation) onto a canvas sized for the rotated result.
    rad = np.radians(angle_deg)
    cw = int(np.ceil(s * (abs(w * np.cos(rad)) + abs(h * np.sin(rad))))) + 2
    ch = int(np.ceil(s * (abs(w * np.sin(rad)) + abs(h * np.cos(rad))))) + 2
    M = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), angle_deg, s)
    M[0, 2] += cw / 2.0 - w / 2.0
    M[1, 2] += ch / 2.0 - h / 2.0
    if s < 0.5:  # shrink most of the way first (area-averaged) so the warp does not alias
        small = (max(1, round(w * s * 2)), max(1, round(h * s * 2)))
        M[:, :2] *= np.array([[w / small[0], h / small[1]]])  # warp now reads the smaller image
        prem = cv2.resize(prem, small, interpolation=cv2.INTER_AREA)
    return cv2.warpAffine(prem, M, (cw, ch), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def paste_occluder(
    image,
    face_box,
    occluder: Occluder,
    *,
    rel_scale: float,
    centre_rel=(0.5, 0.5),
    angle_deg: float = 0.0,
    face_mask=None,
) -> PasteResult:
    """Paste ``occluder`` onto ``image`` (HxWx3 uint8 RGB) over ``face_box`` (see the module doc)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be HxWx3 uint8 RGB, got {img.shape} {img.dtype}")
    if not (np.isfinite(rel_scale) and rel_scale > 0):
        raise ValueError(f"rel_scale must be > 0, got {rel_scale!r}")
    x0, y0, x1, y1 = _box(face_box)
    h, w = img.shape[:2]
    face = face_region(img.shape, face_box, face_mask)
    layer = _transformed_rgba(occluder, rel_scale * max(x1 - x0, y1 - y0), angle_deg)
    lh, lw = layer.shape[:2]
    cx = x0 + centre_rel[0] * (x1 - x0)
    cy = y0 + centre_rel[1] * (y1 - y0)
    return _composite(img, layer, int(round(cx - lw / 2.0)), int(round(cy - lh / 2.0)), face, occluder.name)


def _composite(img: np.ndarray, layer: np.ndarray, ox: int, oy: int, face: np.ndarray, name: str) -> PasteResult:
    """Alpha-composite the premultiplied RGBA ``layer`` with its top-left corner at (ox, oy)."""
    h, w = img.shape[:2]
    lh, lw = layer.shape[:2]
    # Intersection of the layer with the image.
    ix0, iy0, ix1, iy1 = max(ox, 0), max(oy, 0), min(ox + lw, w), min(oy + lh, h)
    out = img.astype(np.float32)
    mask = np.zeros((h, w), bool)
    if ix1 > ix0 and iy1 > iy0:
        patch = layer[iy0 - oy : iy1 - oy, ix0 - ox : ix1 - ox]
        alpha = np.clip(patch[..., 3:], 0.0, 1.0)
        region = out[iy0:iy1, ix0:ix1]
        out[iy0:iy1, ix0:ix1] = region * (1.0 - alpha) + np.clip(patch[..., :3], 0.0, 255.0)
        mask[iy0:iy1, ix0:ix1] = alpha[..., 0] >= 0.5
    n_face = int(face.sum())
    if n_face == 0:
        raise ValueError(f"the face region is empty in a {w}x{h} image")
    frac = float((mask & face).sum()) / n_face
    return PasteResult(np.clip(out + 0.5, 0, 255).astype(np.uint8), mask, frac, name)


def recorded_boxes(occ: Occluder) -> tuple[np.ndarray, np.ndarray]:
    """``(face_box, crop_box)`` of an extracted occluder in its recording's frame (x0, y0, x1, y1)."""
    try:
        face = np.asarray(occ.meta["face_box"], np.float64).reshape(4)
        crop = np.asarray(occ.meta["crop_box"], np.float64).reshape(4)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"occluder {occ.name!r} has no recorded face_box / crop_box (placement 'recorded' needs a "
            "library cut by hpe_jax.occlusion.extract)"
        ) from e
    rgba = np.asarray(occ.rgba)
    if face[2] <= face[0] or face[3] <= face[1] or tuple(crop[2:] - crop[:2]) != (rgba.shape[1], rgba.shape[0]):
        raise ValueError(
            f"occluder {occ.name!r}: face_box {face.tolist()} / crop_box {crop.tolist()} do not fit "
            f"its {rgba.shape[1]}x{rgba.shape[0]} cut-out"
        )
    return face, crop


def paste_recorded(image, face_box, occluder: Occluder, *, face_mask=None) -> PasteResult:
    """Paste ``occluder`` where it was recorded relative to the face (see the module doc)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be HxWx3 uint8 RGB, got {img.shape} {img.dtype}")
    tx0, ty0, tx1, ty1 = _box(face_box)
    face = face_region(img.shape, face_box, face_mask)
    (fx0, fy0, fx1, fy1), crop = recorded_boxes(occluder)
    rgba = np.asarray(occluder.rgba)
    # The recorded face-box region only: occluder pixels outside the recorded face box are dropped.
    cx0, cy0 = crop[:2].astype(int)
    kx0, ky0 = max(int(np.ceil(fx0)), cx0), max(int(np.ceil(fy0)), cy0)
    kx1, ky1 = min(int(np.floor(fx1)), cx0 + rgba.shape[1]), min(int(np.floor(fy1)), cy0 + rgba.shape[0])
    if kx1 <= kx0 or ky1 <= ky0:
        return _composite(img, np.zeros((1, 1, 4), np.float32), 0, 0, face, occluder.name)
    part = rgba[ky0 - cy0 : ky1 - cy0, kx0 - cx0 : kx1 - cx0]
    a = part[..., 3:].astype(np.float32) / 255.0
    prem = np.concatenate([part[..., :3].astype(np.float32) * a, a], axis=2)
    sx, sy = (tx1 - tx0) / (fx1 - fx0), (ty1 - ty0) / (fy1 - fy0)
    # Destination of the kept part's top-left corner, and the layer that holds the scaled part.
    dx, dy = tx0 + (kx0 - fx0) * sx, ty0 + (ky0 - fy0) * sy
    ox, oy = int(np.floor(dx)), int(np.floor(dy))
    lw, lh = int(np.ceil(dx + part.shape[1] * sx)) - ox, int(np.ceil(dy + part.shape[0] * sy)) - oy
    m = np.array([[sx, 0.0, dx - ox], [0.0, sy, dy - oy]], np.float64)
    interp = cv2.INTER_AREA if min(sx, sy) < 1.0 else cv2.INTER_LINEAR
    layer = cv2.warpAffine(
        prem, m, (max(lw, 1), max(lh, 1)), flags=interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    return _composite(img, layer, ox, oy, face, occluder.name)


def rng_for_example(example_id: str, seed: int) -> np.random.Generator:
    """Generator seeded from sha256(example_id, seed): the same occlusion for an example in every run."""
    digest = hashlib.sha256(f"occlude|{seed}|{example_id}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:16], "little"))


def occlude_example(
    image,
    face_box,
    library: OccluderLibrary,
    example_id: str,
    seed: int,
    *,
    kinds=None,
    scale_range=(0.5, 0.9),
    rel_scale: float | None = None,
    face_mask=None,
    placement: str = "random",
) -> PasteResult:
    """Paste one occluder chosen deterministically from (example_id, seed).

    Draw order is fixed (occluder, scale, centre, angle) and independent of ``rel_scale``, so the
    spoon levels place the same spoon at the same spot and angle, only larger. ``placement="recorded"``
    keeps the drawn occluder where it was recorded (``scale_range`` and ``rel_scale`` do not apply).
    """
    if placement not in PLACEMENTS:
        raise ValueError(f"placement must be one of {PLACEMENTS}, got {placement!r}")
    if kinds is None:
        pool = list(library.occluders)
    else:
        pool = [o for k in sorted(set(kinds)) for o in library.of_kind(k)]
    if not pool:
        raise ValueError(f"occluder library {library.path} is empty")
    rng = rng_for_example(example_id, seed)
    occ = pool[int(rng.integers(len(pool)))]
    if placement == "recorded":
        return paste_recorded(image, face_box, occ, face_mask=face_mask)
    drawn_scale = float(rng.uniform(*scale_range))
    centre = (float(rng.uniform(*CENTRE_RANGE_X)), float(rng.uniform(*CENTRE_RANGE_Y)))
    angle = float(rng.uniform(*ANGLE_RANGE))
    return paste_occluder(
        image,
        face_box,
        occ,
        rel_scale=drawn_scale if rel_scale is None else rel_scale,
        centre_rel=centre,
        angle_deg=angle,
        face_mask=face_mask,
    )
