"""In-memory examples in the shared feature layout, from arrays (tests only)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hpe_jax.data.features import make_example
from hpe_jax.data.images import encode_png


def make_in_memory_examples(images: Sequence[np.ndarray], angles: np.ndarray, boxes=None, ids=None) -> list[dict]:
    """One PNG example per image; ``angles`` [n, 3] (yaw, pitch, roll); default box: the lower middle."""
    out = []
    for i, img in enumerate(images):
        h, w = img.shape[:2]
        box = boxes[i] if boxes is not None else (0.25 * w, 0.35 * h, 0.75 * w, 0.9 * h)
        out.append(
            make_example(
                id=ids[i] if ids is not None else f"ex{i:06d}",
                image=encode_png(img),
                yaw=float(angles[i][0]),
                pitch=float(angles[i][1]),
                roll=float(angles[i][2]),
                face_box=box,
            )
        )
    return out
