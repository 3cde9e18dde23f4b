"""The one feature layout shared by every dataset builder (synthetic and real).

Each example keeps the full image plus the face box, so cropping happens in the input pipeline, and a
stable ``id`` that is identical for an example's clean and occluded versions (the teacher store and the
online teacher match twins by it).

Details: docs/internals.md, ``hpe_jax.data.features``.
"""

from __future__ import annotations

import numpy as np
import tensorflow_datasets as tfds

FEATURE_KEYS = ("id", "image", "yaw", "pitch", "roll", "face_box", "landmarks", "occluded_fraction", "occluder")


LANDMARKS_68 = "landmarks_68"  # the 68 fitted points where a release has them (AFLW2000-3D's pt3d_68)


def tfds_features(landmarks_68: bool = False):
    """The ``tfds.features.FeaturesDict`` of the layout above; ``landmarks_68``: with :data:`LANDMARKS_68` too."""
    extra = {}
    if landmarks_68:
        extra[LANDMARKS_68] = tfds.features.Tensor(
            shape=(None, 2), dtype=np.float32, doc="x, y of the 68 fitted points (pt3d_68[:2]); empty if none"
        )
    return tfds.features.FeaturesDict(
        {
            **extra,
            "id": tfds.features.Text(doc="stable id shared by clean and occluded twins"),
            "image": tfds.features.Tensor(shape=(), dtype=np.object_, doc="encoded PNG/JPEG bytes, RGB"),
            "yaw": tfds.features.Scalar(dtype=np.float32, doc="degrees"),
            "pitch": tfds.features.Scalar(dtype=np.float32, doc="degrees"),
            "roll": tfds.features.Scalar(dtype=np.float32, doc="degrees"),
            "face_box": tfds.features.Tensor(shape=(4,), dtype=np.float32, doc="x0, y0, x1, y1 pixels"),
            "landmarks": tfds.features.Tensor(shape=(None, 2), dtype=np.float32, doc="x, y; -1 missing"),
            "occluded_fraction": tfds.features.Scalar(dtype=np.float32, doc="face pixels covered"),
            "occluder": tfds.features.Text(doc="occluder name, '' if clean"),
        }
    )


def make_example(
    *,
    id: str,
    image: bytes,
    yaw: float,
    pitch: float,
    roll: float,
    face_box,
    landmarks=None,
    occluded_fraction: float = 0.0,
    occluder: str = "",
    landmarks_68=None,
) -> dict:
    """One example in the shared layout, validated (raises ValueError naming the id); ``landmarks_68``
    (``[68, 2]``, or ``[0, 2]``: none) only for builders whose features hold it."""
    box = np.asarray(face_box, np.float32).reshape(-1)
    if box.shape != (4,) or not np.all(np.isfinite(box)) or box[2] <= box[0] or box[3] <= box[1]:
        raise ValueError(f"example {id!r}: face_box must be finite x0<x1, y0<y1, got {box.tolist()}")
    if landmarks is None:
        lm = np.zeros((0, 2), np.float32)
    else:
        lm = np.asarray(landmarks, np.float32)
        if lm.ndim != 2 or lm.shape[1] != 2:
            raise ValueError(f"example {id!r}: landmarks must be (n, 2), got {lm.shape}")
    for name, v in (("yaw", yaw), ("pitch", pitch), ("roll", roll)):
        if not np.isfinite(v):
            raise ValueError(f"example {id!r}: {name} is not finite ({v!r})")
    if not isinstance(image, (bytes, bytearray)) or len(image) == 0:
        raise ValueError(f"example {id!r}: image must be non-empty encoded bytes")
    extra = {}
    if landmarks_68 is not None:
        lm68 = np.asarray(landmarks_68, np.float32).reshape(-1, 2)
        if not np.all(np.isfinite(lm68)):
            raise ValueError(f"example {id!r}: landmarks_68 are not finite")
        extra[LANDMARKS_68] = lm68
    return {
        **extra,
        "id": str(id),
        "image": bytes(image),
        "yaw": np.float32(yaw),
        "pitch": np.float32(pitch),
        "roll": np.float32(roll),
        "face_box": box,
        "landmarks": lm,
        "occluded_fraction": np.float32(occluded_fraction),
        "occluder": str(occluder),
    }
