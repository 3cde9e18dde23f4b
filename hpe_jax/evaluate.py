"""Evaluation: mean absolute error of yaw, pitch, roll and their average on in-range samples.

The standard protocol drops samples with any |angle| >= 99 (AFLW2000-3D: 2000 -> 1969); every result
reports how many were kept and dropped. The paper's tables also give the combined average of an
occluded and a clean set: the mean of the two sets' average MAEs.
"""

from __future__ import annotations

import numpy as np

from hpe_jax.bins import in_range_mask
from hpe_jax.model import ANGLE_NAMES


def mae_metrics(pred, true, valid=None) -> dict:
    """MAE per angle and mean over samples whose three true angles are in range (and ``valid``)."""
    pred = np.asarray(pred, np.float64).reshape(-1, 3)
    true = np.asarray(true, np.float64).reshape(-1, 3)
    if pred.shape != true.shape:
        raise ValueError(f"predictions {pred.shape} and labels {true.shape} differ in shape")
    base = np.ones(len(true), bool) if valid is None else np.asarray(valid, bool).reshape(-1)
    keep = base & in_range_mask(true)
    out = {"count": int(keep.sum()), "dropped": int((base & ~keep).sum())}
    if out["count"] == 0:
        raise ValueError("no in-range sample to evaluate")
    err = np.abs(pred[keep] - true[keep])
    for i, name in enumerate(ANGLE_NAMES):
        out[name] = float(err[:, i].mean())
    out["mean"] = float(np.mean([out[n] for n in ANGLE_NAMES]))
    return out


def combined_average(occluded: dict, clean: dict) -> dict:
    """The paper's combined row: per-angle and mean MAE averaged over the occluded and the clean set."""
    out = {name: (occluded[name] + clean[name]) / 2.0 for name in (*ANGLE_NAMES, "mean")}
    out["count"] = occluded["count"] + clean["count"]
    out["dropped"] = occluded.get("dropped", 0) + clean.get("dropped", 0)
    return out


def format_row(name: str, m: dict) -> str:
    return f"{name}: yaw {m['yaw']:.2f}  pitch {m['pitch']:.2f}  roll {m['roll']:.2f}  mean {m['mean']:.2f}  (count {m['count']}, dropped {m['dropped']})"
