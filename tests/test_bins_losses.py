"""bins, expected angle and losses against an independent numpy re-derivation (with gradients)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hpe_jax.nn import bins, losses


def np_softmax(z):
    z = z - z.max(-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(-1, keepdims=True)


def np_bin(a):
    # Written from the definition: bin i covers [-99 + 3 i, -96 + 3 i).
    out = np.empty(np.shape(a), int)
    for idx, v in np.ndenumerate(np.asarray(a, float)):
        out[idx] = next(i for i in range(66) if -99 + 3 * i <= v < -96 + 3 * i)
    return out


def test_bin_edges_and_centres():
    assert bins.bin_centres()[0] == -97.5 and bins.bin_centres()[-1] == 97.5
    # Paper eq. 3: w * (i - (1 + N) / 2) for 1-based i.
    i = np.arange(1, 67)
    np.testing.assert_allclose(bins.bin_centres(), 3 * (i - 67 / 2))


def test_angle_to_bin_matches_definition():
    a = np.random.default_rng(0).uniform(-98.999, 98.999, size=500)
    a = np.concatenate([a, [-99.0, -96.0, 0.0, -0.0001, 98.9999, 96.0]])
    np.testing.assert_array_equal(bins.angle_to_bin(a), np_bin(a))


@pytest.mark.parametrize("bad", [99.0, 99.5, -99.01, 180.0, np.nan])
def test_out_of_range_raises_never_silent_bin(bad):
    with pytest.raises(ValueError, match="outside the binned range"):
        bins.angle_to_bin(np.array([0.0, bad]))
    b, ok = bins.angle_to_bin(np.array([10.0, bad]), out_of_range="mask")
    assert ok.tolist() == [True, False] and 0 <= b.min() and b.max() <= 65


def test_mask_mode_traced_matches_numpy():
    a = np.random.default_rng(1).uniform(-120, 120, size=(40, 3)).astype(np.float32)
    b_np, ok_np = bins.angle_to_bin(a, out_of_range="mask")
    b_j, ok_j = jax.jit(lambda x: bins.angle_to_bin(x, out_of_range="mask"))(jnp.asarray(a))
    np.testing.assert_array_equal(np.asarray(ok_j), ok_np)
    np.testing.assert_array_equal(np.asarray(b_j)[ok_np], b_np[ok_np])


def test_expected_angle_and_hopenet_offset():
    z = np.random.default_rng(2).normal(size=(7, 3, 66)) * 3
    p = np_softmax(z)
    centres = np.array([3 * (i - 67 / 2) for i in range(1, 67)])
    want = (p * centres).sum(-1)
    got = np.asarray(bins.expected_angle(jnp.asarray(z, jnp.float32)))
    np.testing.assert_allclose(got, want, atol=1e-4)
    hop = np.asarray(bins.expected_angle(jnp.asarray(z, jnp.float32), mode="hopenet"))
    np.testing.assert_allclose(hop, (p * (3 * np.arange(66) - 99)).sum(-1), atol=1e-4)
    np.testing.assert_allclose(got - hop, 1.5, atol=1e-4)
    with pytest.raises(ValueError, match="mode"):
        bins.expected_angle(jnp.zeros((1, 66)), mode="left")
    with pytest.raises(ValueError, match="66 logits"):
        bins.expected_angle(jnp.zeros((1, 65)))


def np_pose_loss(z, a, alpha):
    """Independent forward and analytic gradient of the multi-loss."""
    B = z.shape[0]
    p = np_softmax(z)
    c = bins.bin_centres()
    b = np_bin(a)
    onehot = np.eye(66)[b]
    ce = -(np.log(p) * onehot).sum(-1)  # [B, 3]
    e = (p * c).sum(-1)
    se = (e - a) ** 2
    total = ce.mean(0).sum() + alpha * se.mean(0).sum()
    d_ce = (p - onehot) / B
    d_e = 2 * (e - a)[..., None] * p * (c - e[..., None]) / B
    return total, ce.mean(0), se.mean(0), d_ce + alpha * d_e


@pytest.mark.parametrize("alpha", [0.0, 0.5, 2.0, 10.0])
@pytest.mark.slow
def test_pose_loss_value_and_gradient(alpha):
    rng = np.random.default_rng(3)
    z = rng.normal(size=(8, 3, 66)).astype(np.float32)
    a = rng.uniform(-90, 90, size=(8, 3)).astype(np.float32)
    want, ce, se, grad = np_pose_loss(z.astype(np.float64), a.astype(np.float64), alpha)
    total, terms = losses.pose_loss(jnp.asarray(z), jnp.asarray(a), alpha)
    np.testing.assert_allclose(float(total), want, rtol=1e-5)
    np.testing.assert_allclose([float(terms[f"ce_{n}"]) for n in ("yaw", "pitch", "roll")], ce, rtol=1e-5)
    np.testing.assert_allclose([float(terms[f"mse_{n}"]) for n in ("yaw", "pitch", "roll")], se, rtol=1e-5)
    g = jax.grad(lambda x: losses.pose_loss(x, jnp.asarray(a), alpha)[0])(jnp.asarray(z))
    np.testing.assert_allclose(np.asarray(g), grad, atol=1e-5 * max(1.0, np.abs(grad).max()))


def test_pose_loss_masks_invalid_and_out_of_range():
    rng = np.random.default_rng(4)
    z = rng.normal(size=(6, 3, 66)).astype(np.float32)
    a = rng.uniform(-90, 90, size=(6, 3)).astype(np.float32)
    a_bad = a.copy()
    a_bad[5, 1] = 150.0  # out of range: excluded, as if absent
    valid = np.array([1, 1, 1, 1, 0, 1], bool)
    full, _ = losses.pose_loss(jnp.asarray(z[:4]), jnp.asarray(a[:4]), 2.0)
    masked, _ = losses.pose_loss(jnp.asarray(z), jnp.asarray(a_bad), 2.0, valid=jnp.asarray(valid))
    np.testing.assert_allclose(float(masked), float(full), rtol=1e-6)


def test_latent_and_lsr_loss():
    rng = np.random.default_rng(5)
    s, t = rng.normal(size=(2, 4, 16)).astype(np.float32)
    np.testing.assert_allclose(float(losses.latent_loss(s, t)), ((s - t) ** 2).mean(), rtol=1e-6)
    g = jax.grad(lambda x: losses.latent_loss(x, t))(jnp.asarray(s))
    np.testing.assert_allclose(np.asarray(g), 2 * (s - t) / s.size, rtol=1e-5)
    assert float(losses.lsr_loss(3.0, 5.0, 0.25)) == pytest.approx(0.75 * 3 + 0.25 * 5)
    with pytest.raises(ValueError, match="beta"):
        losses.lsr_loss(1.0, 1.0, 1.5)
    with pytest.raises(ValueError, match="alpha"):
        losses.pose_loss(jnp.zeros((1, 3, 66)), jnp.zeros((1, 3)), -1.0)
    with pytest.raises(ValueError, match="shape"):
        losses.latent_loss(np.zeros((2, 3)), np.zeros((2, 4)))
