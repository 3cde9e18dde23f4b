"""Uncertainty from the bins: what the three 66-bin softmaxes say beyond their expectation.

Each head gives a distribution ``p`` over the 66 bins of :mod:`hpe_jax.nn.bins`; the point estimate is its
expectation over :func:`hpe_jax.nn.bins.expectation_points` (bin centres, or Hopenet's left edges). Per
sample and angle this module gives

- ``entropy``: ``-sum p log p`` in nats, 0 (one bin) .. ``log 66`` = 4.19 (uniform);
- ``std``: the standard deviation of the angle under ``p``, in degrees, over the same points as the
  estimate (the two modes differ by a constant shift, so the std is the same in both). It is the spread
  of the discrete distribution: a single bin gives 0 (the 3-degree width inside a bin is not added).

and the analysis that says whether it is informative: the Spearman correlation between uncertainty and
absolute error, the mean uncertainty per group (e.g. per spoon level: it should rise with occlusion),
and a reliability table (error per uncertainty decile; :func:`hpe_jax.evaluation.plotting.reliability_curve`).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from hpe_jax.core.names import NUM_BINS
from hpe_jax.evaluation.metrics import ANGLE_NAMES, check_finite
from hpe_jax.nn.bins import ExpectationMode, expectation_points

Kind = Literal["std", "entropy"]
KINDS = ("std", "entropy")


def bin_probabilities(logits) -> np.ndarray:
    """Softmax over the last axis (66 bins), float64, numerically stable."""
    z = np.asarray(logits, np.float64)
    if z.ndim < 1 or z.shape[-1] != NUM_BINS:
        raise ValueError(f"expected {NUM_BINS} logits on the last axis, got shape {z.shape}")
    if not np.all(np.isfinite(z)):
        faces = z.reshape(z.shape[0], -1) if z.ndim > 1 else z.reshape(1, -1)
        check_finite(faces, "faces' logits")
    e = np.exp(z - z.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def entropy(logits) -> np.ndarray:
    """Entropy (nats) of each softmax over the last axis: shape ``logits.shape[:-1]``."""
    p = bin_probabilities(logits)
    return -np.sum(p * np.log(np.where(p > 0, p, 1.0)), axis=-1)


def angle_mean_std(logits, mode: ExpectationMode = "centre") -> tuple[np.ndarray, np.ndarray]:
    """Expected angle and its standard deviation (degrees) under each softmax over the last axis."""
    p = bin_probabilities(logits)
    points = expectation_points(mode)
    mean = p @ points
    return mean, np.sqrt(np.sum(p * (points - mean[..., None]) ** 2, axis=-1))  # centred: no cancellation


@dataclasses.dataclass(frozen=True)
class BinUncertainty:
    """Per-sample point estimate and uncertainty of the three angles, each ``[N, 3]`` (yaw, pitch, roll)."""

    angles: np.ndarray  # degrees, the softmax expectation (as hpe_jax.nn.bins.expected_angle)
    std: np.ndarray  # degrees
    entropy: np.ndarray  # nats

    def score(self, kind: Kind = "std", angle: str | None = None) -> np.ndarray:
        """``[N]`` uncertainty of one angle, or the mean over the three angles (``angle=None``)."""
        if kind not in KINDS:
            raise ValueError(f"uncertainty kind must be one of {KINDS}, got {kind!r}")
        values = getattr(self, kind)
        if angle is None:
            return values.mean(axis=1)
        if angle not in ANGLE_NAMES:
            raise ValueError(f"angle must be one of {ANGLE_NAMES} or None, got {angle!r}")
        return values[:, ANGLE_NAMES.index(angle)]

    @classmethod
    def concat(cls, parts) -> BinUncertainty:
        """The rows of ``parts`` (one per batch) in order."""
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("angles", "std", "entropy")))

    def records(self) -> list[dict]:
        """One JSON-ready dict per sample: ``{"std": {"yaw": ..}, "entropy": {"yaw": ..}}``."""
        return [
            {kind: {a: float(getattr(self, kind)[i, k]) for k, a in enumerate(ANGLE_NAMES)} for kind in KINDS}
            for i in range(len(self.angles))
        ]


def bin_uncertainty(logits, mode: ExpectationMode = "centre") -> BinUncertainty:
    """Uncertainty of a model's ``[N, 3, 66]`` logits (the heads' order: yaw, pitch, roll)."""
    z = np.asarray(logits, np.float64)
    if z.ndim != 3 or z.shape[1:] != (3, NUM_BINS):
        raise ValueError(f"expected logits of shape [N, 3, {NUM_BINS}], got {z.shape}")
    mean, std = angle_mean_std(z, mode)
    return BinUncertainty(angles=mean, std=std, entropy=entropy(z))


# --------------------------------------------------------------------------------------------- analysis


def _pair(uncertainty, error) -> tuple[np.ndarray, np.ndarray]:
    u = np.asarray(uncertainty, np.float64).reshape(-1)
    e = np.asarray(error, np.float64).reshape(-1)
    if u.shape != e.shape:
        raise ValueError(f"{u.size} uncertainties but {e.size} errors")
    if u.size == 0:
        raise ValueError("no sample to analyse")
    return u, e


def spearman(uncertainty, error) -> dict:
    """Spearman rank correlation between uncertainty and absolute error: ``{"rho", "pvalue", "count"}``.

    ``rho`` near +1: the more uncertain, the worse (informative); near 0: uninformative. It is NaN when
    one side is constant (no ranking to compare).
    """
    u, e = _pair(uncertainty, np.abs(np.asarray(error, np.float64)))
    if u.size < 2 or np.ptp(u) == 0 or np.ptp(e) == 0:
        return {"rho": float("nan"), "pvalue": float("nan"), "count": int(u.size)}
    from scipy import stats  # here: scipy.stats takes ~0.6 s to import, and only this function needs it

    res = stats.spearmanr(u, e)
    return {"rho": float(res.statistic), "pvalue": float(res.pvalue), "count": int(u.size)}


def spearman_per_angle(unc: BinUncertainty, true, kind: Kind = "std") -> dict[str, dict]:
    """:func:`spearman` of each angle's uncertainty against its absolute error, and of the three-angle
    mean uncertainty against the mean absolute error (key ``"mean"``). ``true`` is ``[N, 3]`` degrees."""
    true = np.asarray(true, np.float64).reshape(-1, 3)
    err = np.abs(unc.angles - true)
    out = {a: spearman(unc.score(kind, a), err[:, k]) for k, a in enumerate(ANGLE_NAMES)}
    out["mean"] = spearman(unc.score(kind), err.mean(axis=1))
    return out


def uncertainty_by_group(uncertainty, groups) -> list[dict]:
    """Mean and median uncertainty per group (e.g. spoon level), groups in sorted order:
    ``[{"group", "count", "mean", "median"}]``."""
    u = np.asarray(uncertainty, np.float64).reshape(-1)
    g = np.asarray(groups).reshape(-1)
    if u.shape != g.shape:
        raise ValueError(f"{u.size} uncertainties but {g.size} group labels")
    rows = []
    for key in sorted(set(g.tolist())):
        sel = u[g == key]
        rows.append({"group": key, "count": int(sel.size), "mean": float(sel.mean()), "median": float(np.median(sel))})
    return rows


def reliability_table(uncertainty, error, bins: int = 10) -> list[dict]:
    """Absolute error per uncertainty quantile (deciles by default), least uncertain first.

    Samples are ranked by uncertainty (ties in input order) and split into ``bins`` groups of equal size
    (differing by at most one); fewer samples than bins give one group per sample. Each row:
    ``{"bin", "count", "uncertainty_min", "uncertainty_max", "uncertainty_mean", "error_mean", "error_median"}``.
    A calibrated uncertainty gives an error that rises from the first row to the last.
    """
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    u, e = _pair(uncertainty, np.abs(np.asarray(error, np.float64)))
    order = np.argsort(u, kind="stable")
    rows = []
    for i, idx in enumerate(np.array_split(order, min(bins, u.size))):
        rows.append(
            {
                "bin": i + 1,
                "count": int(idx.size),
                "uncertainty_min": float(u[idx].min()),
                "uncertainty_max": float(u[idx].max()),
                "uncertainty_mean": float(u[idx].mean()),
                "error_mean": float(e[idx].mean()),
                "error_median": float(np.median(e[idx])),
            }
        )
    return rows


def reliability_tables(
    models: dict[str, tuple[BinUncertainty, np.ndarray]], kind: Kind = "std", bins: int = 10
) -> dict[str, list[dict]]:
    """:func:`reliability_table` of the mean uncertainty against the mean absolute error, per model
    (``{name: (uncertainty, true [N, 3])}``), ready for :func:`hpe_jax.evaluation.plotting.reliability_curve`."""
    out = {}
    for name, (unc, true) in models.items():
        err = np.abs(unc.angles - np.asarray(true, np.float64).reshape(-1, 3)).mean(axis=1)
        out[name] = reliability_table(unc.score(kind), err, bins)
    return out
