"""Angle bins of the Hopenet family: 66 bins of 3 degrees covering [-99, 99).

Bin ``i`` covers ``[-99 + 3 i, -96 + 3 i)``; its centre is ``-97.5 + 3 i``, which equals the paper's
``w * (i - (1 + N) / 2)`` for 1-based ``i`` (eq. 3, N = 66, w = 3).
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from hpe_jax.core.names import ANGLE_MAX, ANGLE_MIN, BIN_WIDTH, EXPECTATION_MODES, NUM_BINS

ExpectationMode = Literal["centre", "hopenet"]  # spec.EXPECTATION_MODES


def bin_centres() -> np.ndarray:
    """Centres of the 66 bins in degrees: -97.5, -94.5, ..., 97.5."""
    return ANGLE_MIN + BIN_WIDTH * (np.arange(NUM_BINS, dtype=np.float64) + 0.5)


def bin_left_edges() -> np.ndarray:
    """Left edges of the 66 bins in degrees: -99, -96, ..., 96 (Hopenet's expectation points)."""
    return ANGLE_MIN + BIN_WIDTH * np.arange(NUM_BINS, dtype=np.float64)


def angle_to_bin(angles, *, out_of_range: Literal["raise", "mask"] = "raise"):
    """Integer bin of each angle (degrees): ``floor((angle + 99) / 3)``.

    Angles outside [-99, 99) have no bin. Hopenet's code silently produced bin 66 or -1 for them (and
    crashed the loss). Here ``out_of_range="raise"`` (default) raises a ``ValueError`` naming the first
    offending value; ``out_of_range="mask"`` returns ``(bins, valid)`` where invalid entries get bin 0
    and ``valid`` is False, for callers that drop or weight them.

    Works on numpy arrays (host side, where the check can raise) and on traced jax arrays with
    ``out_of_range="mask"``.
    """
    if out_of_range not in ("raise", "mask"):
        raise ValueError(f"out_of_range must be 'raise' or 'mask', got {out_of_range!r}")
    if isinstance(angles, jax.Array) and out_of_range == "mask":
        a = angles.astype(jnp.float32)
        valid = jnp.isfinite(a) & (a >= ANGLE_MIN) & (a < ANGLE_MAX)
        bins = jnp.floor((a - ANGLE_MIN) / BIN_WIDTH).astype(jnp.int32)
        return jnp.where(valid, jnp.clip(bins, 0, NUM_BINS - 1), 0), valid
    a = np.asarray(angles, dtype=np.float64)
    valid = np.isfinite(a) & (a >= ANGLE_MIN) & (a < ANGLE_MAX)
    bins = np.floor((np.where(valid, a, 0.0) - ANGLE_MIN) / BIN_WIDTH).astype(np.int32)
    # Float rounding can put 98.99999999 into bin 66; the range check above already excluded >= 99.
    bins = np.clip(bins, 0, NUM_BINS - 1)
    if out_of_range == "mask":
        return np.where(valid, bins, 0).astype(np.int32), valid
    if not valid.all():
        bad = a[~valid].ravel()[0]
        raise ValueError(
            f"angle {bad!r} deg is outside the binned range [{ANGLE_MIN}, {ANGLE_MAX}); "
            f"{int((~valid).sum())} of {a.size} angles are out of range. Filter samples with "
            "in_range_mask() or call angle_to_bin(..., out_of_range='mask')."
        )
    return bins


def expectation_points(mode: ExpectationMode = "centre") -> np.ndarray:
    """The 66 angles (degrees) a softmax is averaged over: bin centres, or Hopenet's left edges."""
    if mode == "centre":
        return bin_centres()
    if mode == "hopenet":
        return bin_left_edges()
    raise ValueError(f"expected_angle mode must be one of {EXPECTATION_MODES}, got {mode!r}")


def expected_angle(logits, mode: ExpectationMode = "centre", axis: int = -1):
    """Angle in degrees as the softmax expectation over the bins.

    ``mode="centre"`` (default, the paper's eq. 3): ``sum_i p_i * centre_i``.
    ``mode="hopenet"``: Hopenet's code, ``sum_i p_i * 3 i - 99`` (left edges, 1.5 deg lower); use it only
    with weights trained that way (imported Hopenet checkpoints record it in their metadata).
    """
    points = expectation_points(mode)
    if logits.shape[axis] != NUM_BINS:
        raise ValueError(f"expected {NUM_BINS} logits on axis {axis}, got shape {tuple(logits.shape)}")
    probs = jax.nn.softmax(jnp.asarray(logits, jnp.float32), axis=axis)
    points = jnp.asarray(points, jnp.float32)
    return jnp.tensordot(probs, points, axes=([axis % probs.ndim], [0]))
