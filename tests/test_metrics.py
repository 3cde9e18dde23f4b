"""The metrics: the geodesic error against scipy's Rotation, known pairs, its place in mae_metrics, the
label filters, and the per-set Markdown table."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hpe_jax.evaluation import metrics
from hpe_jax.evaluation.metrics import combined_average, geodesic_deg, mae_metrics, rotation_matrices


def scipy_pose_para(angles) -> Rotation:
    """The Pose_Para convention written independently with scipy: R = Rx(-pitch) Ry(yaw) Rz(roll), i.e.
    intrinsic x-y-z ("XYZ") angles (-pitch, yaw, roll) in degrees."""
    a = np.asarray(angles, np.float64).reshape(-1, 3)
    return Rotation.from_euler("XYZ", np.stack([-a[:, 1], a[:, 0], a[:, 2]], axis=1), degrees=True)


def random_poses(rng, n):
    return np.stack([rng.uniform(-99, 99, n), rng.uniform(-99, 99, n), rng.uniform(-99, 99, n)], axis=1)


def test_rotation_matrices_are_the_pose_para_convention():
    poses = random_poses(np.random.default_rng(0), 50)
    np.testing.assert_allclose(rotation_matrices(poses), scipy_pose_para(poses).as_matrix(), atol=1e-12)


def test_geodesic_matches_scipy_on_random_poses():
    rng = np.random.default_rng(1)
    a, b = random_poses(rng, 500), random_poses(rng, 500)
    b[:100] = a[:100] + rng.normal(0, 2, (100, 3))  # small errors too, where arccos(trace) loses precision
    expected = np.degrees((scipy_pose_para(a).inv() * scipy_pose_para(b)).magnitude())
    got = geodesic_deg(a, b)
    np.testing.assert_allclose(got, expected, atol=1e-9)
    assert got.min() >= 0 and got.max() <= 180
    np.testing.assert_allclose(geodesic_deg(b, a), got, atol=1e-9)  # symmetric


def test_geodesic_known_pairs():
    rng = np.random.default_rng(2)
    poses = random_poses(rng, 20)
    np.testing.assert_allclose(geodesic_deg(poses, poses), 0.0, atol=1e-6)
    # A pure yaw change of d degrees (pitch = roll = 0) is a rotation of d degrees about one axis.
    d = np.array([0.5, 3.0, 10.0, 45.0, 90.0, 179.0])
    start = rng.uniform(-80, 0, len(d))
    zeros = np.zeros_like(d)
    np.testing.assert_allclose(
        geodesic_deg(np.stack([start, zeros, zeros], 1), np.stack([start + d, zeros, zeros], 1)), d, atol=1e-9
    )
    # Wrap: yaw 170 vs -170 is 20 degrees apart on the sphere, though the Euler error is 340.
    assert geodesic_deg([[170.0, 0, 0]], [[-170.0, 0, 0]])[0] == pytest.approx(20.0)
    # Never more than the sum of the three Euler errors (triangle inequality on the three factors).
    a, b = random_poses(rng, 200), random_poses(rng, 200)
    assert np.all(geodesic_deg(a, b) <= np.abs(a - b).sum(1) + 1e-9)
    with pytest.raises(ValueError, match="differ in shape"):
        geodesic_deg(np.zeros((2, 3)), np.zeros((3, 3)))


def test_mae_metrics_geodesic_on_the_kept_samples_and_keys_kept():
    rng = np.random.default_rng(3)
    true = random_poses(rng, 40)
    true[:5, 0] = 120.0  # out of range: dropped
    pred = true + rng.normal(0, 5, true.shape)
    valid = np.ones(40, bool)
    valid[5] = False
    m = mae_metrics(pred, true, valid)
    assert {"count", "dropped", "yaw", "pitch", "roll", "mean", "geodesic_mean", "geodesic_median"} <= set(m)
    assert m["count"] == 34 and m["dropped"] == 5
    geo = geodesic_deg(pred[6:], true[6:])
    assert m["geodesic_mean"] == pytest.approx(geo.mean()) and m["geodesic_median"] == pytest.approx(np.median(geo))
    assert m["yaw"] == pytest.approx(np.abs(pred[6:, 0] - true[6:, 0]).mean())
    # The combined row averages the geodesic figures too.
    c = combined_average(m, mae_metrics(true[6:], true[6:]))
    assert c["geodesic_mean"] == pytest.approx(m["geodesic_mean"] / 2, abs=1e-6)


def test_label_filters_standard_official_and_the_occlusion_level_notebooks_one_sided():
    true = np.array([[10, 20, 30], [99.0, 0, 0], [-99.0, 0, 0], [-120, 0, 0], [0, 0, 130], [0, -99.5, 0]], float)
    pred = np.zeros_like(true)
    counts = {f: mae_metrics(pred, true, label_filter=f)["count"] for f in ("standard", "official", "official_spoon")}
    # standard [-99, 99); official |a| <= 99; official_spoon: a <= 99 (below -99 kept, as `label > abs(99)`).
    assert counts == {"standard": 2, "official": 3, "official_spoon": 5}
    assert mae_metrics(pred, true, label_filter="official_spoon")["yaw"] == pytest.approx((10 + 99 + 99 + 120 + 0) / 5)
    with pytest.raises(ValueError, match="label_filter must be one of"):
        mae_metrics(pred, true, label_filter="nope")


def test_markdown_table_formats_cells_and_takes_a_header():
    md = metrics.markdown_table([{"x": 1.23456, "y": None, "z": "text"}, {"x": 2}], ["x", "y", "z"], digits=3)
    assert md.splitlines() == ["| x | y | z |", "|---|---|---|", "| 1.235 | – | text |", "| 2 | – | – |"]
    md = metrics.markdown_table([{0: "a", 1: "b"}], range(2), header=["A", "A"])  # repeated titles, distinct keys
    assert md.splitlines()[0] == "| A | A |" and md.splitlines()[2] == "| a | b |"


def test_in_range_mask_per_sample():
    a = np.array([[0, 0, 0], [0, 99, 0], [-98.9, 50, 98.9], [np.nan, 0, 0]])
    assert metrics.in_range_mask(a).tolist() == [True, False, True, False]


def test_non_finite_predictions_are_an_error_not_a_number():
    """Issue 38: a model that outputs NaN or inf got a table of nan; only in-range samples are counted."""
    true = np.array([[1.0, 2, 3], [4, 5, 6], [7, 8, 9], [150, 0, 0]])
    pred = true.copy()
    pred[0, 1], pred[2, 0], pred[3, 0] = np.nan, np.inf, np.nan  # the last sample's label is out of range
    with pytest.raises(metrics.NonFiniteError, match=r"^2 of 3 predictions are not finite"):
        metrics.mae_metrics(pred, true)
    assert metrics.mae_metrics(np.where(np.isfinite(pred), pred, 0.0)[:2], true[:2])["count"] == 2


def test_several_models_on_one_pass_score_as_each_alone():
    from hpe_jax.evaluation.evaluate import evaluate_batches, evaluate_many

    rng = np.random.default_rng(3)
    batches = [
        {
            "image": rng.normal(size=(4, 2)).astype(np.float32),
            "angles": rng.uniform(-90, 90, (4, 3)).astype(np.float32),
            "valid": np.array([True, True, True, k < 2]),
        }
        for k in range(3)
    ]
    models = {"a": lambda x: np.repeat(x[:, :1] * 10, 3, 1), "b": lambda x: np.repeat(x[:, 1:] * 20, 3, 1)}
    calls = []
    many = evaluate_many(models, (calls.append(1) or b for b in batches), label_filter="standard")
    assert len(calls) == 3  # the batches are read once for both models
    true, valid = (np.concatenate([b[k] for b in batches]) for k in ("angles", "valid"))
    for name, predict in models.items():
        pred = np.concatenate([predict(b["image"]) for b in batches])
        assert many[name] == mae_metrics(pred, true, valid, label_filter="standard")
        assert evaluate_batches(predict, batches) == many[name]


def test_dropped_samples_never_reach_the_model():
    """Issue 42: a sample whose label the filter drops is not predicted (the notebooks skip it before the
    network); the rest are re-packed into full batches of the loader's size, and the figures, counts and
    dropped counts are those of scoring every row."""
    from hpe_jax.evaluation.evaluate import evaluate_many

    rng = np.random.default_rng(4)
    batches = []
    for k in range(5):
        angles = rng.uniform(-90, 90, (8, 3)).astype(np.float32)
        angles[rng.random(8) < 0.3, k % 3] = 120.0  # out of range
        batches.append({"image": angles * 2.0, "angles": angles, "valid": np.arange(8) < (8 if k < 4 else 5)})
    seen = []

    def model(images):
        seen.append(images.shape[0])
        assert np.all(np.abs(images) <= 2 * 99) or np.all(images == 0)  # kept rows, or the last batch's padding
        return images[:, ::-1] / 2.0 + 1.0

    many = evaluate_many({"m": model}, batches, label_filter="standard")["m"]
    true, valid = (np.concatenate([b[k] for b in batches]) for k in ("angles", "valid"))
    pred = true[:, ::-1] + 1.0
    reference = mae_metrics(pred, true, valid, label_filter="standard")
    assert many == pytest.approx(reference)
    assert many["dropped"] == reference["dropped"] > 0 and many["count"] == reference["count"]
    assert seen == [8] * -(-reference["count"] // 8)  # fewer calls than the 5 loader batches, all of size 8
    assert len(seen) < len(batches)


def test_a_set_with_every_label_dropped_is_an_error():
    from hpe_jax.evaluation.evaluate import evaluate_many

    batch = {"image": np.zeros((2, 3)), "angles": np.full((2, 3), 150.0, np.float32), "valid": np.ones(2, bool)}
    with pytest.raises(ValueError, match="no in-range sample"):
        evaluate_many({"m": lambda x: pytest.fail("the model ran")}, [batch])


def test_several_sets_run_as_one_stream_and_score_as_each_alone():
    """Issue 42: the kept faces of several sets share batches (a set's last rows with the next set's
    first), so only the stream's last batch is padded; each set's figures, counts and dropped counts are
    :func:`evaluate_many`'s on that set alone, for every model, under each set's own label filter."""
    from hpe_jax.evaluation.evaluate import evaluate_many, evaluate_sets

    rng = np.random.default_rng(5)

    def batches_of(n_batches, last):
        out = []
        for k in range(n_batches):
            angles = rng.uniform(-90, 90, (8, 3)).astype(np.float32)
            angles[rng.random(8) < 0.2, k % 3] = 120.0
            out.append(
                {"image": angles * 2.0, "angles": angles, "valid": np.arange(8) < (8 if k < n_batches - 1 else last)}
            )
        return out

    sets = {
        "a": (batches_of(3, 5), "standard"),
        "b": (batches_of(2, 3), "standard"),
        "c": (batches_of(1, 8), "official"),
    }
    models = {"m": lambda x: x[:, ::-1] / 2.0 + 1.0, "n": lambda x: x / 2.0 - 3.0}
    seen = []

    def counting(fn):
        def run(images):
            seen.append(len(images))
            return fn(images)

        return run

    got = evaluate_sets({name: counting(fn) for name, fn in models.items()}, sets, batch_size=8)
    assert list(got) == ["a", "b", "c"]
    for set_name, (batches, label_filter) in sets.items():
        alone = evaluate_many(models, batches, label_filter=label_filter)
        for name in models:
            assert got[set_name][name] == pytest.approx(alone[name])
            assert got[set_name][name]["dropped"] == alone[name]["dropped"]
    kept = sum(next(iter(got[s].values()))["count"] for s in sets)
    assert seen == [8] * (2 * -(-kept // 8))  # both models, every batch full size, one padded batch in all
