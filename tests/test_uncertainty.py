"""Uncertainty from the 66-bin softmaxes: entropy and std on logits with known answers, and the analysis."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from hpe_jax.core.names import NUM_BINS
from hpe_jax.evaluation import uncertainty as U
from hpe_jax.nn.bins import bin_centres, bin_left_edges, expected_angle


def gaussian_logits(mu, sigma):
    """Logits of a discretised Gaussian over the bin centres: [..., 66]."""
    mu, sigma = np.asarray(mu, np.float64)[..., None], np.asarray(sigma, np.float64)[..., None]
    return -((bin_centres() - mu) ** 2) / (2 * sigma**2)


def test_std_is_the_numpy_std_of_the_bin_distribution_in_both_modes():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 3, size=(8, 3, NUM_BINS))
    unc = U.bin_uncertainty(logits, mode="centre")
    p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    for n in range(8):
        for k in range(3):
            # numpy's own weighted moments of the angle distribution
            c = bin_centres()
            mean = np.average(c, weights=p[n, k])
            np.testing.assert_allclose(
                unc.std[n, k], math.sqrt(np.average((c - mean) ** 2, weights=p[n, k])), rtol=1e-10
            )
            np.testing.assert_allclose(unc.entropy[n, k], -(p[n, k] * np.log(p[n, k])).sum(), rtol=1e-10)
    np.testing.assert_allclose(unc.angles, np.asarray(expected_angle(jnp.asarray(logits))), atol=1e-3)
    hop = U.bin_uncertainty(logits, mode="hopenet")
    np.testing.assert_allclose(hop.angles, np.asarray(expected_angle(jnp.asarray(logits), mode="hopenet")), atol=1e-3)
    np.testing.assert_allclose(hop.angles, unc.angles - 1.5, atol=1e-9)  # left edges: 1.5 deg lower
    np.testing.assert_allclose(hop.std, unc.std, atol=1e-9)  # a shift leaves the spread unchanged
    assert np.allclose(bin_left_edges() + 1.5, bin_centres())


def test_sharper_logits_give_lower_entropy_and_std():
    sigmas = np.array([1.0, 3.0, 6.0, 12.0, 24.0])
    logits = gaussian_logits(np.full_like(sigmas, 10.0), sigmas)
    h, (mean, std) = U.entropy(logits), U.angle_mean_std(logits)
    assert np.all(np.diff(h) > 0) and np.all(np.diff(std) > 0)
    # Wide enough to be sampled well, narrow enough not to be cut by +-99: the std is the Gaussian's.
    np.testing.assert_allclose(std[2:4], sigmas[2:4], rtol=0.02)
    np.testing.assert_allclose(mean[1:4], 10.0, atol=0.05)


def test_extremes_uniform_and_one_bin():
    uniform = np.zeros((1, 3, NUM_BINS))
    unc = U.bin_uncertainty(uniform)
    np.testing.assert_allclose(unc.entropy, math.log(NUM_BINS))
    np.testing.assert_allclose(unc.std, 3.0 * math.sqrt((NUM_BINS**2 - 1) / 12))  # discrete uniform, width 3
    one = np.full((1, 3, NUM_BINS), -1e4)
    one[..., 40] = 0.0
    unc = U.bin_uncertainty(one)
    np.testing.assert_allclose(unc.entropy, 0.0, atol=1e-12)
    np.testing.assert_allclose(unc.std, 0.0, atol=1e-9)
    np.testing.assert_allclose(unc.angles, bin_centres()[40])


def test_scores_records_and_bad_input():
    logits = np.stack([gaussian_logits(0.0, 3.0), gaussian_logits(0.0, 6.0), gaussian_logits(0.0, 12.0)])[None]
    unc = U.bin_uncertainty(logits)
    assert unc.score("std", "yaw")[0] < unc.score("std", "pitch")[0] < unc.score("std", "roll")[0]
    np.testing.assert_allclose(unc.score("entropy"), unc.entropy.mean(1))
    rec = unc.records()
    assert len(rec) == 1 and rec[0]["std"]["roll"] == pytest.approx(unc.std[0, 2])
    with pytest.raises(ValueError, match=r"\[N, 3, 66\]"):
        U.bin_uncertainty(np.zeros((2, 66)))
    with pytest.raises(ValueError, match="NaN"):
        U.bin_uncertainty(np.full((1, 3, 66), np.nan))
    with pytest.raises(ValueError, match="kind"):
        unc.score("variance")
    with pytest.raises(ValueError, match="mode"):
        U.angle_mean_std(logits, mode="edges")


def test_spearman_sees_informative_and_uninformative_uncertainty():
    rng = np.random.default_rng(1)
    err = rng.exponential(5.0, 300)
    assert U.spearman(err * 2 + 1, err)["rho"] == pytest.approx(1.0)  # monotone: perfect ranking
    assert U.spearman(-err, err)["rho"] == pytest.approx(-1.0)
    noise = U.spearman(rng.normal(size=300), err)
    assert abs(noise["rho"]) < 0.2 and noise["count"] == 300
    assert U.spearman(err, -err)["rho"] == pytest.approx(1.0)  # errors enter as absolute values
    assert math.isnan(U.spearman(np.ones(10), np.arange(10))["rho"])
    with pytest.raises(ValueError, match="3 uncertainties but 2 errors"):
        U.spearman([1, 2, 3], [1, 2])


def test_spearman_per_angle_on_logits_whose_spread_tracks_the_error():
    # Predictions spread around the truth with a per-sample sigma; the softmax has that sigma: informative.
    rng = np.random.default_rng(2)
    n = 200
    true = rng.uniform(-40, 40, (n, 3))
    sigma = rng.uniform(2, 15, (n, 3))
    pred = true + rng.normal(size=(n, 3)) * sigma
    unc = U.bin_uncertainty(gaussian_logits(pred, sigma))
    table = U.spearman_per_angle(unc, true)
    assert set(table) == {"yaw", "pitch", "roll", "mean"}
    assert all(table[a]["rho"] > 0.3 for a in table)
    shuffled = U.BinUncertainty(unc.angles, unc.std[rng.permutation(n)], unc.entropy)
    assert abs(U.spearman_per_angle(shuffled, true)["mean"]["rho"]) < 0.2


def test_uncertainty_by_group():
    rows = U.uncertainty_by_group([1.0, 2.0, 3.0, 10.0, 20.0], [2, 2, 2, 1, 1])
    assert rows == [
        {"group": 1, "count": 2, "mean": 15.0, "median": 15.0},
        {"group": 2, "count": 3, "mean": 2.0, "median": 2.0},
    ]
    with pytest.raises(ValueError, match="group labels"):
        U.uncertainty_by_group([1.0], [1, 2])


def test_reliability_table_deciles():
    rng = np.random.default_rng(3)
    u = rng.permutation(100).astype(float)
    rows = U.reliability_table(u, 2 * u)
    assert [r["bin"] for r in rows] == list(range(1, 11)) and all(r["count"] == 10 for r in rows)
    assert rows[0]["uncertainty_min"] == 0 and rows[0]["uncertainty_max"] == 9 and rows[-1]["uncertainty_max"] == 99
    np.testing.assert_allclose([r["error_mean"] for r in rows], 2 * (np.arange(10) * 10 + 4.5))
    assert len(U.reliability_table([1.0, 2.0, 3.0], [1.0, 1.0, 1.0])) == 3  # fewer samples than bins
    assert sum(r["count"] for r in U.reliability_table(np.arange(23.0), np.arange(23.0))) == 23
    with pytest.raises(ValueError, match="bins"):
        U.reliability_table([1.0], [1.0], bins=0)


def test_reliability_curve_writes_png_and_pdf(tmp_path):
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    from hpe_jax.evaluation import plotting

    rng = np.random.default_rng(4)
    true = rng.uniform(-40, 40, (60, 3))
    sigma = rng.uniform(2, 15, (60, 3))
    unc = U.bin_uncertainty(gaussian_logits(true + rng.normal(size=(60, 3)) * sigma, sigma))
    tables = U.reliability_tables({"a": (unc, true), "b": (unc, true + 1.0)})
    assert set(tables) == {"a", "b"} and len(tables["a"]) == 10
    fig = plotting.reliability_curve(tables, path=tmp_path / "plots" / "reliability")
    assert len(fig.axes[0].lines) == 2
    for suffix, magic in ((".png", b"\x89PNG"), (".pdf", b"%PDF")):
        assert (tmp_path / "plots" / f"reliability{suffix}").read_bytes()[:4] == magic
