"""hpe_jax.evaluation.analysis: numeric companions against independent computations, yaw binning, tidy rows
from a fake sweep directory, and the figures (Agg backend)."""

import json

import numpy as np
import pytest

from hpe_jax.evaluation import analysis, plotting, studies


@pytest.fixture
def agg():
    """matplotlib (the notebooks extra) on the Agg backend; figures closed afterwards."""
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    yield
    plt.close("all")


# ------------------------------------------------------------------ numeric companions


def brute_force_preservation(high, low, k):
    """Independent re-derivation: full distance matrices, the diagonal excluded by +inf."""

    def knn(x):
        d = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
        np.fill_diagonal(d, np.inf)
        return np.argsort(d, axis=1)[:, :k]

    a, b = knn(high), knn(low)
    return np.mean([len(set(ra) & set(rb)) / k for ra, rb in zip(a, b)])


def test_neighbourhood_preservation_of_an_isometry_is_one():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(80, 6))
    q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    y = x @ q * 3.0 + 7.0  # rotation, scale and shift keep every neighbour ranking
    assert studies.neighbourhood_preservation(x, y, k=8) == pytest.approx(1.0)


def test_neighbourhood_preservation_of_a_random_map_is_near_chance():
    rng = np.random.default_rng(1)
    n, k = 300, 10
    x, y = rng.normal(size=(n, 5)), rng.normal(size=(n, 2))
    got = studies.neighbourhood_preservation(x, y, k=k)
    assert got == pytest.approx(brute_force_preservation(x, y, k))
    assert abs(got - k / (n - 1)) < 0.02


def test_neighbourhood_preservation_matches_brute_force_on_a_lossy_projection():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(120, 4))
    y = x[:, :2]  # dropping two of four dimensions keeps some neighbourhoods, not all
    got = studies.neighbourhood_preservation(x, y, k=7)
    assert got == pytest.approx(brute_force_preservation(x, y, 7))
    assert 0.1 < got < 0.95


def test_neighbourhood_preservation_rejects_bad_input():
    x = np.zeros((10, 3))
    with pytest.raises(ValueError, match="k must be"):
        studies.neighbourhood_preservation(x, x[:, :2], k=10)
    with pytest.raises(ValueError, match="10 points in the latent space but 9"):
        studies.neighbourhood_preservation(x, x[:9, :2], k=3)


def test_knn_yaw_error_is_near_zero_for_a_recoverable_map_and_large_for_noise():
    rng = np.random.default_rng(3)
    yaw = rng.uniform(-90, 90, size=400)
    # A 2-D curve from which yaw is an exact (smooth) function: neighbours share yaw.
    points = np.stack([np.cos(np.radians(yaw)), np.sin(np.radians(yaw))], axis=1)
    assert studies.knn_yaw_error(points, yaw, k=5) < 1.5
    noise = rng.normal(size=(400, 2))
    # Uninformative map: kNN averaging gives roughly the yaw spread's mean absolute deviation.
    assert studies.knn_yaw_error(noise, yaw, k=5) > 30


def test_knn_yaw_error_matches_a_hand_written_cross_validation():
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(50, 2))
    yaw = pts[:, 0] * 20 + rng.normal(size=50)
    from sklearn.model_selection import KFold

    preds = np.empty(50)
    for train, test in KFold(5, shuffle=True, random_state=0).split(pts):
        d = ((pts[test][:, None] - pts[train][None]) ** 2).sum(-1)
        nearest = np.argsort(d, axis=1)[:, :5]
        preds[test] = yaw[train][nearest].mean(1)
    assert studies.knn_yaw_error(pts, yaw, k=5, folds=5, seed=0) == pytest.approx(np.abs(preds - yaw).mean())


def test_mean_latent_distance_and_distances_need_aligned_ids():
    a = np.array([[0.0, 0.0], [1.0, 1.0]])
    b = np.array([[3.0, 4.0], [1.0, 1.0]])
    assert studies.mean_latent_distance(a, b) == pytest.approx(2.5)

    def lat(name, z, ids):
        z = np.asarray(z, np.float32)
        return studies.Latents(name, "s", z, np.zeros((len(z), 3)), np.zeros((len(z), 3)), ids, np.zeros(len(z)))

    t_clean = lat("tc", b, ["x", "y"])
    d = studies.latent_distances(lat("so", b, ["x", "y"]), lat("to", a, ["x", "y"]), t_clean)
    assert d["student_occ_vs_teacher_clean"] == 0.0
    assert d["teacher_occ_vs_teacher_clean"] == pytest.approx(2.5)
    assert d["teacher_clean_norm"] == pytest.approx((5 + np.sqrt(2)) / 2, rel=1e-6)
    with pytest.raises(ValueError, match="different examples"):
        studies.latent_distances(lat("so", b, ["y", "x"]), lat("to", a, ["x", "y"]), t_clean)


def test_tsne_2d_is_seeded_keeps_clusters_apart_and_keeps_local_neighbourhoods():
    rng = np.random.default_rng(5)
    centres = rng.normal(scale=20, size=(3, 64))
    x = np.concatenate([c + rng.normal(size=(30, 64)) for c in centres])
    xy = studies.tsne_2d(x, seed=0)
    assert xy.shape == (90, 2)
    np.testing.assert_allclose(xy, studies.tsne_2d(x, seed=0))
    # Well separated clusters stay apart: the cluster index is recovered exactly from map neighbours.
    labels = np.repeat(np.arange(3), 30).astype(float)
    assert studies.knn_yaw_error(xy, labels, k=5) == 0.0
    # A 2-D sheet hidden in 64 dimensions: the map keeps most neighbourhoods (chance is 5 / 89).
    q, _ = np.linalg.qr(rng.normal(size=(64, 64)))
    sheet = rng.uniform(-1, 1, size=(90, 2)) @ q[:2] * 10
    assert studies.neighbourhood_preservation(sheet, studies.tsne_2d(sheet, seed=0), k=5) > 0.5


# ------------------------------------------------------------------ yaw ranges, ordering


def test_yaw_range_labels_follow_half_open_bins_with_a_closed_last_bin():
    yaw = np.array([-90, -45.0001, -45, -15, 0, 14.999, 15, 45, 89.9, 90, 90.01, -90.01, np.nan])
    want = [0, 0, 1, 2, 2, 2, 3, 4, 4, 4, -1, -1, -1]
    # Independent derivation: the bin whose [lo, hi) (or [lo, hi] for the last) contains each yaw.
    edges = studies.YAW_EDGES
    derived = []
    for y in yaw:
        hit = [i for i in range(5) if edges[i] <= y < edges[i + 1] or (i == 4 and y == edges[5])]
        derived.append(hit[0] if hit else -1)
    assert derived == want
    assert studies.yaw_range_labels(yaw).tolist() == want
    assert studies.yaw_range_names() == ["[-90, -45)", "[-45, -15)", "[-15, 15)", "[15, 45)", "[45, 90]"]


def test_worst_first_orders_by_mean_error():
    err = np.array([[1, 1, 1], [9, 0, 0], [0, 0, 0], [2, 2, 2]], float)
    assert studies.worst_first(err).tolist() == [1, 3, 0, 2]


# ------------------------------------------------------------------ a fake sweep directory

OCC, CLEAN = "synthetic_heads/occluded_smoke:test", "synthetic_heads/clean_smoke:test"


def metrics(mae_occ, mae_clean, seed=0):
    def m(v):
        return {"yaw": v, "pitch": v + 1, "roll": v + 2, "mean": v + 1, "count": 96, "dropped": 0}

    return {"seed": seed, "eval": {OCC: m(mae_occ), CLEAN: m(mae_clean)}}


def write_fake_sweep(root, name="beta_sweep", values=(0.0, 0.999), seeds=(0,), teacher=True):
    """A sweep dir in experiments.grid's layout, with made-up MAEs (occluded = 10 + 2 * index + seed)."""
    sweep = root / name
    cells = []
    for i, v in enumerate(values):
        for s in seeds:
            d = f"beta_{v:g}" + (f"/seed_{s}" if len(seeds) > 1 else "")
            cells.append({"name": f"beta_{v:g}", "label": f"β = {v:g}", "seed": s, "dir": d, "value": v})
            (sweep / d).mkdir(parents=True)
            (sweep / d / "metrics.json").write_text(json.dumps(metrics(10 + 2 * i + s, 5 + i, s)))
    if teacher:
        (sweep / "teacher").mkdir(parents=True)
        (sweep / "teacher" / "metrics.json").write_text(json.dumps(metrics(30, 4)))
    plan = {
        "sweep": name,
        "param": "beta",
        "teacher_row": teacher,
        "tables": ["pairs"],
        "cells": cells,
        "base": {"eval_sets": [OCC, CLEAN], "data_dir": None},
    }
    (sweep / "plan.json").write_text(json.dumps(plan))
    return sweep


def test_load_sweep_gives_one_tidy_row_per_method_seed_and_set(tmp_path):
    root = write_fake_sweep(tmp_path, seeds=(0, 1))
    rows = analysis.load_sweep(root)
    assert len(rows) == (2 * 2 + 1) * 2  # (2 cells x 2 seeds + teacher) x 2 sets
    teacher = analysis.select(rows, kind="teacher", set=OCC)
    assert len(teacher) == 1 and teacher[0]["mean"] == 31 and teacher[0]["set_kind"] == "occluded"
    r = analysis.select(rows, method="β = 0.999", seed=1, set=CLEAN)[0]
    assert (r["value"], r["set_kind"], r["yaw"], r["roll"]) == (0.999, "clean", 6, 8)
    avg = analysis.select(analysis.mean_over_seeds(rows), method="β = 0.999", set=OCC)[0]
    assert avg["yaw"] == pytest.approx(12.5) and avg["yaw_std"] == pytest.approx(0.5) and avg["seeds"] == 2


def test_param_curve_orders_cells_by_value_and_leaves_the_teacher_out(tmp_path):
    root = write_fake_sweep(tmp_path, values=(0.999, 0.0, 0.5))
    c = analysis.param_curve(root, OCC)
    assert c["values"] == [0.0, 0.5, 0.999] and c["param"] == "beta"
    # cell index i has occluded mean 10 + 2 i + 1: values listed as (0.999 -> i 0, 0.0 -> i 1, 0.5 -> i 2)
    assert c["mean"] == [13, 15, 11] and c["std"] == [0, 0, 0]
    with pytest.raises(ValueError, match="no finished cell"):
        analysis.param_curve(root, "nope/x:test")


def test_compare_runs_matches_methods_by_label(tmp_path):
    a = write_fake_sweep(tmp_path / "a")
    b = write_fake_sweep(tmp_path / "b", values=(0.0, 0.5), teacher=False)
    rows = analysis.compare_runs(a, b, names=("a", "b"))
    by = {(r["method"], r["set"]): r for r in rows}
    assert by[("β = 0", OCC)]["delta_mean"] == 0  # same made-up value in both runs
    assert by[("β = 0.5", OCC)]["a_mean"] is None and by[("β = 0.5", OCC)]["b_mean"] == 13
    assert by[("β = 0.999", CLEAN)]["b_mean"] is None and by[("β = 0.999", CLEAN)]["delta_mean"] is None
    assert len(rows) == 4 * 2  # teacher, β 0, 0.5, 0.999 on two sets
    md = analysis.markdown_table(rows, ["method", "set", "a_mean", "b_mean"])
    assert "| β = 0.5 | " in md and "–" in md


def write_log(path, evals, steps_per_epoch=3, final=True, per_epoch=True):
    """A training log as hpe_jax.training.train.fit writes it: training windows every 2 steps and at epoch ends
    (0-based epoch of their last step), an ``eval`` row after each epoch in ``evals`` ((occluded, clean)
    average MAEs) unless not ``per_epoch``, and the final per-set rows unless not ``final``."""
    rows, step = [], 0
    for occ, clean in evals:
        for _ in range(steps_per_epoch):
            step += 1
            if step % 2 == 0 or step % steps_per_epoch == 0:
                rows.append({"step": step, "epoch": (step - 1) // steps_per_epoch, "loss": 1.0})
        ev = metrics(occ - 1, clean - 1)["eval"]  # metrics() gives mean = value + 1
        if per_epoch:
            rows.append({"step": step, "eval": ev})
    if final:
        rows += [{"step": step, "eval_set": s, **m} for s, m in ev.items()]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_epoch_curves_read_every_run_after_each_epoch_and_the_teacher_from_its_pretraining(tmp_path, agg):
    root = write_fake_sweep(tmp_path, values=(0.0, 0.999), seeds=(0, 1))
    pre = tmp_path / "pretrained" / "abc"
    write_log(pre / "metrics.jsonl", [(14.0, 12.0), (13.0, 11.0), (12.6, 11.2)])
    rec = json.loads((root / "teacher" / "metrics.json").read_text())
    (root / "teacher" / "metrics.json").write_text(json.dumps({**rec, "pretrained_dir": str(pre)}))
    write_log(root / "beta_0.999" / "seed_0" / "metrics.jsonl", [(11.0, 10.0), (9.0, 8.0)], steps_per_epoch=4)
    write_log(root / "beta_0.999" / "seed_1" / "metrics.jsonl", [(11.5, 10.5)], final=False)  # still running
    write_log(root / "beta_0" / "seed_0" / "metrics.jsonl", [(9.0, 8.0)], per_epoch=False)  # none during training
    curves = analysis.epoch_curves(root)
    by = {c["label"]: c for c in curves}
    assert sorted(by) == ["Teacher (pretrained here on clean faces)", "β = 0.999, seed 0", "β = 0.999, seed 1"]
    t = by["Teacher (pretrained here on clean faces)"]
    assert t["epochs"] == [1, 2, 3] and t["occluded"] == [14.0, 13.0, 12.6] and t["clean"] == [12.0, 11.0, 11.2]
    assert t["combined"] == pytest.approx([13.0, 12.0, 11.9])
    assert by["β = 0.999, seed 0"]["epochs"] == [1, 2] and by["β = 0.999, seed 1"]["combined"] == [11.0]
    rows, columns = analysis.epoch_table(curves)
    assert columns == ["run", "epoch 1", "epoch 2", "epoch 3", "last epoch change %"]
    first = rows[0]
    assert first["epoch 3"] == pytest.approx(11.9) and first["last epoch change %"] == pytest.approx(-100 * 0.1 / 12)
    assert rows[2]["last epoch change %"] is None and "epoch 2" not in rows[2]
    fig = plotting.epoch_curves(curves)
    assert [tuple(line.get_xdata()) for line in fig.axes[0].get_lines()] == [(1, 2, 3), (1, 2), (1,)]


def test_missing_results_name_the_command_that_creates_them(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"python -m experiments\.beta_sweep"):
        analysis.sweep_dir(tmp_path, "beta_sweep")
    root = write_fake_sweep(tmp_path)
    assert analysis.sweep_dir(tmp_path, "beta_sweep") == root
    with pytest.raises(FileNotFoundError, match=r"--only beta_0\.999"):
        analysis.model_dir(root, "beta_0.999")
    assert analysis.occluded_clean_pair(root) == (OCC, CLEAN)
    with pytest.raises(ValueError, match="spoon_level"):
        studies.severity_sets(root)


def test_severity_mae_reads_levels_and_coverage(tmp_path, agg):
    sets = [f"synthetic_heads/spoon_level_{k}_smoke:test" for k in (2, 1)]
    sweep = tmp_path / "severity_sweep"
    for cell, base in (("teacher", 20.0), ("lsr", 10.0)):
        (sweep / cell).mkdir(parents=True)
        ev = {
            s: {"yaw": base + k, "pitch": 0.0, "roll": 0.0, "mean": base + k, "count": 9} for s, k in zip(sets, (2, 1))
        }
        (sweep / cell / "metrics.json").write_text(json.dumps({"seed": 0, "eval": ev}))
    plan = {
        "sweep": "severity_sweep",
        "param": "beta",
        "teacher_row": True,
        "tables": ["severity"],
        "cells": [{"name": "lsr", "label": "LSR", "seed": 0, "dir": "lsr", "value": 0.999}],
        "base": {"eval_sets": sets},
    }
    (sweep / "plan.json").write_text(json.dumps(plan))
    (sweep / "severity_levels.json").write_text(json.dumps({sets[0]: 0.2, sets[1]: 0.1}))
    rows = studies.severity_mae(sweep)
    assert [(r["method"], r["level"], r["mean"], r["covered_pct"]) for r in rows] == [
        ("LSR", 1, 11.0, 10.0),
        ("LSR", 2, 12.0, 20.0),
        ("Teacher (trained here on clean faces)", 1, 21.0, 10.0),
        ("Teacher (trained here on clean faces)", 2, 22.0, 20.0),
    ]
    fig = plotting.severity_curve(rows)
    xs = [tuple(line.get_xdata()) for line in fig.axes[0].get_lines()]
    assert xs[0] == pytest.approx((10.0, 20.0))  # coverage in percent on x


def test_deltas_to_the_baseline_cell_are_paired_by_seed(tmp_path):
    root = write_fake_sweep(tmp_path, values=(0.0, 0.999), seeds=(0, 1))
    rows = analysis.load_sweep(root)
    assert analysis.baseline_method(rows) == "β = 0"
    (d,) = analysis.deltas_to_baseline(analysis.select(rows, set=OCC), "β = 0")  # cells only: no teacher bar
    assert (d["method"], d["seeds"], d["mean"], d["mean_std"]) == ("β = 0.999", 2, pytest.approx(2.0), 0.0)
    d = analysis.deltas_to_baseline(analysis.select(rows, set=OCC), "Teacher (trained here on clean faces)")
    assert [(r["method"], r["seeds"], r["mean"]) for r in d] == [("β = 0", 2, -19.5), ("β = 0.999", 2, -17.5)]
    assert d[0]["mean_std"] == pytest.approx(0.5)  # one teacher run against each seed: the cells' seed spread
    alone = write_fake_sweep(tmp_path / "alpha", values=(0.5,))
    assert analysis.baseline_method(analysis.load_sweep(alone)).startswith("Teacher")  # no beta-0 cell


def test_seeds_of_a_sweep_compare_cell_by_cell(tmp_path):
    root = write_fake_sweep(tmp_path, values=(0.0, 0.999), seeds=(0, 1))
    assert analysis.seeds_of(root) == [0, 1]
    rows = analysis.compare_seeds(root, 0, 1)
    assert len(rows) == 4  # 2 cells x 2 sets; made-up MAEs: occluded seed 1 = seed 0 + 1, clean alike
    assert [r["delta_mean"] for r in rows if r["set"] == OCC] == [pytest.approx(1.0)] * 2
    assert [r["delta_mean"] for r in rows if r["set"] == CLEAN] == [pytest.approx(0.0)] * 2
    assert {r["method"] for r in rows} == {"β = 0", "β = 0.999"}  # the teacher has no seeds to compare
    assert analysis.seeds_of(write_fake_sweep(tmp_path / "one", seeds=(0,))) == [0]


# ------------------------------------------------------------------ figures


def test_figures_draw_what_they_are_given(tmp_path, agg):
    root = write_fake_sweep(tmp_path, values=(0.0, 0.5, 0.999))
    rows = analysis.deltas_to_baseline(analysis.select(analysis.load_sweep(root), set=OCC), "β = 0")
    fig = plotting.bar_delta(rows, "β = 0", "occluded")
    assert len(fig.axes[0].patches) == 4 * len(rows) == 8  # one bar per (angle, cell): the baseline is the zero
    heights = sorted({round(p.get_height(), 6) for p in fig.axes[0].patches})
    assert heights == [2.0, 4.0]  # beta 0.5 and 0.999: occluded MAE 12 and 14 against beta 0's 10
    curves = [dict(analysis.param_curve(root, s), name=n) for s, n in ((OCC, "occluded"), (CLEAN, "clean"))]
    fig = plotting.param_curves(curves)
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == ["0", "0.5", "0.999"]
    yaw = np.array([-80, -30, 0, 30, 80, 95.0])
    fig = plotting.tsne_scatter(np.arange(12.0).reshape(6, 2), yaw)
    assert len(fig.axes[0].collections) == 6  # five yaw ranges plus out-of-range
    img = np.zeros((48, 48, 3), np.uint8)
    drawn = plotting.with_axes(img, (30, 10, 0))
    assert drawn.any() and not img.any()


# ------------------------------------------------------------------ uncertainty


@pytest.mark.slow
def test_uncertainty_study_rows_groups_and_reliability(tmp_path):
    import cv2
    from flax import nnx
    from scipy import stats

    from hpe_jax.data.features import make_example
    from hpe_jax.data.pipeline import ArraySource
    from hpe_jax.evaluation.inference import ExportRunner
    from hpe_jax.evaluation.uncertainty import bin_uncertainty
    from hpe_jax.nn.checkpoint import export_model
    from hpe_jax.nn.export_meta import model_record
    from hpe_jax.nn.networks import create_model

    model = create_model(18, seed=1)
    _, params, stats_ = nnx.split(model, nnx.Param, nnx.BatchStat)
    meta = model_record(18, 32)
    export = export_model(tmp_path / "m" / "model", params.to_pure_dict(), stats_.to_pure_dict(), meta)
    rng = np.random.default_rng(0)

    def source(noise, yaws):
        exs = []
        for i, yaw in enumerate(yaws):
            img = np.clip(rng.normal(128, noise, (48, 48, 3)), 0, 255).astype(np.uint8)
            exs.append(
                make_example(
                    id=f"ex{i}",
                    image=cv2.imencode(".png", img)[1].tobytes(),
                    yaw=yaw,
                    pitch=-5.0,
                    roll=3.0 * i,
                    face_box=np.array([8, 8, 40, 40], np.float32),
                    occluded_fraction=noise / 100,
                )
            )
        return ArraySource(exs)

    sets = {"clean": source(10, [0, 20, -40, 60, 10, 30]), "L1": source(60, [5, 120, -10, 45, 80, -70])}
    study = studies.uncertainty_study(export, sets, n=6, bins=3, name="tiny")
    rows = {r["set"]: r for r in study["sets"]}
    assert [r["set"] for r in study["sets"]] == ["clean", "L1"] and rows["L1"]["count"] == 5  # yaw 120 dropped
    assert rows["clean"]["covered_pct"] == pytest.approx(10.0) and rows["L1"]["covered_pct"] == pytest.approx(60.0)
    assert [g["group"] for g in study["by_set"]] == ["clean", "L1"]

    # Independently: the runner's logits of the kept crops, their std, and scipy's Spearman.
    runner = ExportRunner(export)
    lat = studies.compute_latents(runner, sets["L1"], n=6, keep_crops=True)
    keep = np.abs(lat.angles).max(axis=1) < 99
    _, logits = runner.forward(lat.crops)
    unc = bin_uncertainty(logits[keep])
    err = np.abs(lat.predictions[keep] - lat.angles[keep]).mean(axis=1)
    assert rows["L1"]["std_mean"] == pytest.approx(unc.std.mean(), rel=1e-4)
    assert study["by_set"][1]["mean"] == pytest.approx(unc.std.mean(), rel=1e-4)
    assert rows["L1"]["mae"] == pytest.approx(err.mean(), rel=1e-4)
    assert rows["L1"]["rho"] == pytest.approx(stats.spearmanr(unc.std.mean(axis=1), err).statistic, abs=1e-6)
    table = study["reliability"]["tiny, L1"]
    assert [r["count"] for r in table] == [2, 2, 1]
    assert [r["uncertainty_mean"] for r in table] == sorted(r["uncertainty_mean"] for r in table)
    assert rows["clean"]["std_mean"] != rows["L1"]["std_mean"]
