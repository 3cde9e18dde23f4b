"""The robustness harness: every model on clean, occluded and spoon levels 1-6, tables, plots, cache.

Smoke scale: the synthetic_heads standard configs built with 12 test images (``Builder.SPLIT_SIZES``
shrunk, in a temporary data dir) and two untrained ResNet-18 exports at 32 px; the peers run when
../shared holds their ONNX files. The real AFLW2000 sample (24 of its 120 pairs) is built from ``$HPE_MANUAL_DIR``.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

import data_builders.synthetic_heads.synthetic_heads_dataset_builder as shb
from experiments import robustness as cli
from hpe_jax.core.paths import shared_dir
from hpe_jax.harness import robustness as rb

LABELS = [label for _, label in rb.COLUMNS]


SHIPPED_PEERS = ("fsanet", "whenet", "lightweight")


def _peers() -> str:
    d = shared_dir()
    have = d is not None and all((d / "models" / p).is_dir() for p in SHIPPED_PEERS)
    return ",".join(SHIPPED_PEERS) if have else ""


def _export(path, seed: int):
    from flax import nnx

    from hpe_jax.nn.checkpoint import export_model
    from hpe_jax.nn.export_meta import model_record
    from hpe_jax.nn.networks import create_model

    _, params, stats = nnx.split(create_model(18, seed=seed), nnx.Param, nnx.BatchStat)
    return export_model(path, params.to_pure_dict(), stats.to_pure_dict(), model_record(18, 32))


@pytest.fixture(scope="module")
def world(module_tmp):
    root = module_tmp
    exports = {"teacher": _export(root / "teacher" / "model", 1), "student": _export(root / "student" / "model", 2)}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(shb.Builder, "SPLIT_SIZES", {"train": 1, "test": 12})
        base = ["--data-dir", str(root / "tfds"), "--out", str(root / "out"), "--batch-size", "8"]
        first = base + ["--checkpoint", str(exports["teacher"])]
        if _peers():
            first += ["--peers", _peers()]
        assert cli.main(first) == 0  # builds the eight sets on first use
        second = first + ["--checkpoint", f"lsr={exports['student']}"]
        yield {"root": root, "out": root / "out", "exports": exports, "second": second, "base": base, "mp": mp}


@pytest.fixture(scope="module")
def rerun(world):
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli.main(world["second"]) == 0
    return buf.getvalue()


@pytest.mark.slow
def test_table_has_every_model_on_every_set(world, rerun):
    doc = json.loads((world["out"] / "robustness_synthetic_heads.json").read_text())
    models = ["teacher", "lsr", *filter(None, _peers().split(","))]
    assert [m["name"] for m in doc["models"]] == models
    assert [s["column"] for s in doc["sets"]] == LABELS
    for name in models:
        assert list(doc["results"][name]) == LABELS
        for label in LABELS:
            m = doc["results"][name][label]["metrics"]
            assert m["count"] == 12 and 0 <= m["geodesic_median"] <= 180 and m["mean"] > 0
    table = (world["out"] / "robustness_synthetic_heads.md").read_text()
    for name in models:  # one row per model in both the MAE and the geodesic table
        assert len(re.findall(rf"^\| {name} \|", table, flags=re.M)) >= 2
    header = table.splitlines()[1]
    assert all(f"| {label}" in header for label in LABELS)
    rows = list(filter(None, (world["out"] / "robustness_synthetic_heads.csv").read_text().splitlines()))
    assert len(rows) == 1 + len(models) * len(LABELS)


def test_every_model_sees_the_same_examples_and_coverage_grows_with_level(world, rerun):
    cache = [json.loads(p.read_text()) for p in (world["out"] / "cache").glob("*.json")]
    by_set = {}
    for r in cache:
        by_set.setdefault(r["set"], []).append(r)
    for results in by_set.values():
        assert len({tuple(r["ids"]) for r in results}) == 1
        assert len({r["occluded_fraction"] for r in results}) == 1
    doc = json.loads((world["out"] / "robustness_synthetic_heads.json").read_text())
    cov = doc["coverage_pct"]
    assert doc["occluder_library"] is None  # the synthetic world's sets paste nothing at build time
    assert cov["clean"] == 0 and cov["occluded"] > 0
    levels = [cov[f"L{k}"] for k in range(1, 7)]
    assert all(a < b for a, b in zip(levels, levels[1:])), levels


def test_rerun_with_one_more_model_evaluates_only_that_one(world, rerun):
    n_peers = len(list(filter(None, _peers().split(","))))
    assert f"{len(LABELS)} evaluated, {len(LABELS) * (1 + n_peers)} from the cache" in rerun


def test_uncertainty_of_our_exports(world, rerun):
    doc = json.loads((world["out"] / "robustness_synthetic_heads.json").read_text())
    for name in ("teacher", "lsr"):
        for label in LABELS:
            u = doc["results"][name][label]["uncertainty"]
            assert u["std_mean"] > 0 and u["spearman"]["mean"]["count"] == 12
            assert sum(r["count"] for r in u["reliability"]) == 12
    for peer in filter(None, _peers().split(",")):
        assert "uncertainty" not in doc["results"][peer]["clean"]
    assert "Spearman" in (world["out"] / "robustness_synthetic_heads.md").read_text()


def test_plots_are_written(world, rerun):
    out = world["out"]
    for stem in (
        "robustness_synthetic_heads",
        "reliability_synthetic_heads_teacher",
        "reliability_synthetic_heads_lsr",
    ):
        for suffix in (".png", ".pdf"):
            assert (out / f"{stem}{suffix}").stat().st_size > 1000, stem + suffix


def test_robustness_curve_draws_one_line_per_model(agg_backend):
    from hpe_jax.evaluation import plotting

    lines = {"a": [(0.0, 5.0), (20.0, 8.0), (10.0, 6.0)], "b": [(0.0, 4.0), (10.0, 9.0)]}
    fig = plotting.robustness_curve(lines, {"a": (15.0, 7.0), "b": (15.0, 10.0)})
    drawn = [tuple(line.get_xdata()) for line in fig.axes[0].get_lines() if line.get_linestyle() != "None"]
    assert drawn == [(0.0, 10.0, 20.0), (0.0, 10.0)]  # sorted by coverage, occluded points unjoined


def test_a_model_far_above_the_others_is_drawn_apart(agg_backend):
    """Issue 54: an 18 deg model beside four ~5 deg peers gets its own panel and scale."""
    from hpe_jax.evaluation import plotting
    from hpe_jax.harness import robustness_tables as rt

    peers = {f"peer{i}": [(0.0, 4.0 + i / 4), (30.0, 6.0 + i / 4)] for i in range(4)}
    lines = {**peers, "ours": [(0.0, 17.0), (30.0, 19.0)]}
    points = {"ours": (20.0, 18.0), "peer0": (20.0, 5.0)}
    assert rt.outliers(lines, points) == ["ours"]
    assert rt.outliers(peers) == []  # no gap: one panel
    assert rt.outliers({**peers, "close": [(0.0, 7.0), (30.0, 9.0)]}) == []  # 9 < 1.5 x 6.75
    assert rt.outliers({"a": [(0, 1.0)], "b": [(0, 9.0)]}) == []  # two models: nothing to keep apart from
    fig = plotting.robustness_curve(lines, points, apart=rt.outliers(lines, points))
    left, right = fig.axes[:2]
    names = lambda ax: [line.get_label() for line in ax.get_lines() if not line.get_label().startswith("_")]
    assert names(right) == ["ours"] and "ours" not in names(left) and len(names(left)) == 5  # 4 peers + marker key
    assert left.get_ylim()[1] < 10 < right.get_ylim()[0]


@pytest.fixture
def agg_backend():
    import matplotlib

    matplotlib.use("Agg")


def _error_line(capsys, argv) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_errors_are_one_line(world, capsys, tmp_path, monkeypatch):
    base = world["base"]
    assert "nosuchpeer" in _error_line(capsys, base + ["--peers", "nosuchpeer"])
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "bad", "files": ["x.onnx"], "input": {"name": "x"}}')
    assert f"{bad}: input.size: missing" in _error_line(capsys, base + ["--peer-spec", str(bad)])
    assert str(tmp_path / "missing") in _error_line(capsys, base + ["--checkpoint", str(tmp_path / "missing")])
    assert "no model" in _error_line(capsys, base)
    monkeypatch.setenv("HPE_MANUAL_DIR", str(tmp_path / "empty"))
    monkeypatch.setenv("HOME", str(tmp_path))
    line = _error_line(
        capsys,
        [
            "--dataset",
            "aflw2000_3d",
            "--data-dir",
            str(tmp_path / "tfds"),
            "--out",
            str(tmp_path / "out"),
            "--checkpoint",
            str(world["exports"]["teacher"]),
        ],
    )
    assert "aflw2000_3d" in line and "downloaded by hand" in line
    assert not (tmp_path / "out" / "robustness_aflw2000_3d.md").exists()


@pytest.mark.slow
def test_peers_on_the_real_aflw2000_sample(aflw_sample, tmp_path, monkeypatch):
    if not _peers():
        pytest.skip("peer models absent from ../shared/models")
    manual = tmp_path / "manual" / "aflw2000_3d" / "AFLW2000"
    manual.mkdir(parents=True)
    for mat in sorted(aflw_sample.glob("*.mat"))[:24]:  # 24 of the 120 pairs: eight configs are built
        for f in (mat, mat.with_suffix(".jpg")):
            os.symlink(f, manual / f.name)
    monkeypatch.setenv("HPE_MANUAL_DIR", str(tmp_path / "manual"))
    # A user's own model by its spec file: here Lightweight's ONNX under another name, next to the spec.
    from hpe_jax.harness.peer_spec import spec_to_dict
    from hpe_jax.harness.peers import LIGHTWEIGHT

    mine = tmp_path / "mine"
    mine.mkdir()
    os.symlink(shared_dir() / "models" / "lightweight" / "lightweight.onnx", mine / "m.onnx")
    (mine / "mine.json").write_text(json.dumps(spec_to_dict(LIGHTWEIGHT) | {"name": "mine", "files": ["m.onnx"]}))
    out = tmp_path / "out"
    argv = [
        "--dataset",
        "aflw2000_3d",
        "--peers",
        _peers(),
        "--peer-spec",
        str(mine / "mine.json"),
        "--data-dir",
        str(tmp_path / "tfds"),
        "--out",
        str(out),
    ]
    assert cli.main(argv) == 0
    doc = json.loads((out / "robustness_aflw2000_3d.json").read_text())
    cov = doc["coverage_pct"]
    levels = [cov[f"L{k}"] for k in range(1, 7)]
    assert cov["clean"] == 0 and all(a < b for a, b in zip(levels, levels[1:])), levels
    assert [m["name"] for m in doc["models"]] == [*SHIPPED_PEERS, "mine"]
    for column in ("clean", "L3"):  # the same model under its spec file: the same figures
        assert doc["results"]["mine"][column]["metrics"] == doc["results"]["lightweight"][column]["metrics"]
    for peer in SHIPPED_PEERS:
        clean, l6 = (doc["results"][peer][c]["metrics"] for c in ("clean", "L6"))
        assert 0 < clean["count"] <= 24 and clean["mean"] < 15  # real faces: published-model accuracy
        assert np.isfinite(l6["geodesic_mean"])
    assert (out / "robustness_aflw2000_3d.png").is_file() and (out / "robustness_aflw2000_3d.pdf").is_file()


def test_a_peers_cache_key_follows_its_model_files(tmp_path):
    from hpe_jax.harness.peer_spec import spec_to_dict
    from hpe_jax.harness.peers import LIGHTWEIGHT

    spec = tmp_path / "mine.json"
    spec.write_text(json.dumps(spec_to_dict(LIGHTWEIGHT) | {"name": "mine", "files": ["m.onnx"]}))
    (ref,) = rb.parse_peers(str(spec))
    assert (ref.name, ref.kind, ref.target) == ("mine", "peer", str(spec))
    with pytest.raises(rb.RobustnessError, match=r"model file 'm\.onnx' not found"):
        rb.model_key(ref)
    (tmp_path / "m.onnx").write_bytes(b"weights, first export")
    first = rb.model_key(ref)
    (tmp_path / "m.onnx").write_bytes(b"weights, re-exported")  # same spec, same file name, a new model
    assert rb.model_key(ref) != first and rb.model_key(ref) == rb.model_key(ref)


def test_the_sets_follow_the_checkpoints_preset_and_a_synthetic_model_is_noted_on_real_faces(tmp_path):
    """Issue 43: smoke checkpoints meet the _smoke sets they were trained and tested on, unless --suffix
    says otherwise; a model of the synthetic world evaluated on a real dataset says it is not for real faces."""
    from flax import nnx

    from hpe_jax.nn.checkpoint import export_model
    from hpe_jax.nn.export_meta import model_record
    from hpe_jax.nn.networks import create_model

    def export(path, eval_sets):
        _, params, stats = nnx.split(create_model(18, seed=0), nnx.Param, nnx.BatchStat)
        cfg = {"train_sets": ["synthetic_heads/occluded_smoke:train"], "eval_sets": eval_sets}
        return export_model(path, params.to_pure_dict(), stats.to_pure_dict(), model_record(18, 32, config=cfg))

    smoke = rb.parse_checkpoint(str(export(tmp_path / "s" / "model", ["synthetic_heads/occluded_smoke:test"])))
    plain = rb.parse_checkpoint(str(export(tmp_path / "p" / "model", ["synthetic_heads/clean:test"])))
    assert rb.matching_suffix([smoke], "synthetic_heads") == "_smoke"
    assert rb.matching_suffix([plain], "synthetic_heads") == ""
    assert rb.matching_suffix([smoke, plain], "synthetic_heads") == ""  # they disagree: the plain sets
    assert rb.matching_suffix([smoke], "aflw2000_3d") == ""
    said = []
    with pytest.raises(rb.RobustnessError):  # stops at the first set it cannot open, after the note
        rb.run_study([smoke], "aflw2000_3d", data_dir=tmp_path / "none", log=said.append)
    assert said and said[0].startswith("note: s was trained on synthetic_heads/occluded_smoke:train only")


def test_a_capped_study_builds_nothing(tmp_path):
    """Issue 43: ``--max-examples 40`` built all eight synthetic sets whole (556 MB); now none is built."""
    export = _export(tmp_path / "m" / "model", 4)
    argv = ["--checkpoint", f"mine={export}", "--data-dir", str(tmp_path / "tfds"), "--out", str(tmp_path / "out")]
    assert cli.main(argv + ["--max-examples", "3", "--batch-size", "4"]) == 0
    assert not list((tmp_path / "tfds").glob("synthetic_heads/*/*/dataset_info.json"))
    study = json.loads(next((tmp_path / "out").glob("robustness_*.json")).read_text())
    results = study["results"]["mine"]
    assert len(results) == 8 and all(r["metrics"]["count"] + r["metrics"]["dropped"] == 3 for r in results.values())


@pytest.mark.slow
def test_a_folder_of_pairs_is_a_study_of_its_own(tmp_path, capsys):
    """Issue 43: --dataset-dir builds the clean, occluded and spoon-level sets of an AFLW2000-style folder
    (no symlink into $HPE_MANUAL_DIR by hand), into the study's own folder, and caches them apart."""
    folder = Path(__file__).resolve().parent.parent / "data_builders" / "aflw2000_3d" / "dummy_data" / "AFLW2000"
    export = _export(tmp_path / "m" / "model", 3)
    argv = ["--checkpoint", f"mine={export}", "--dataset-dir", str(folder), "--out", str(tmp_path / "out")]
    assert cli.main(argv + ["--batch-size", "4"]) == 0
    err = capsys.readouterr().err
    assert "[1/8] mine on aflw2000_3d/clean:test ..." in err and re.search(r"\[8/8\] .* ~\d+ s left", err)
    (table,) = (tmp_path / "out").glob("robustness_aflw2000_3d.md")
    text = table.read_text()
    assert "| mine |" in text and "L6" in text
    built = {p.name for p in (tmp_path / "out" / "folders").glob("*/tfds/aflw2000_3d/*")}
    assert {"clean", "occluded", "spoon_level_6"} <= built
    assert cli.main(argv + ["--dataset", "biwi_kinect"]) == 2


@pytest.mark.parametrize(
    "content",
    [b"[]", b"{}", b"\xff\xfe not utf-8", b'{"key": "K", "model": "other", "set": "S", "metrics": {}}', b"{"],
    ids=["list", "empty", "not-utf8", "another-model", "truncated"],
)
def test_a_cache_entry_that_is_not_this_models_result_is_recomputed(tmp_path, content):
    """Issue 53: ``[]`` or ``{}`` gave a traceback, non-UTF-8 bytes an error naming no file, and an entry copied
    from another model was used as is. Each is now a miss (recomputed)."""
    cache, model = rb.ResultCache(tmp_path), rb.ModelRef("m", "export", "dir")
    good = {"model": "m", "set": "S", "metrics": {"yaw": 1.0, "pitch": 2.0, "roll": 3.0, "mean": 2.0, "count": 5}}
    cache.put(model, "K", good)
    assert cache.get(model, "K", "S") == good  # the result as it was put
    assert cache.get(model, "K", "other set") is None and cache.get(rb.ModelRef("n", "export", "d"), "K", "S") is None
    cache.path(model, "K").write_bytes(content)
    assert cache.get(model, "K", "S") is None


def test_concurrent_starts_share_one_folder_link(tmp_path):
    """Issue 53: folder_manual_dir raised FileExistsError in 1 of 20 concurrent starts."""
    from concurrent.futures import ThreadPoolExecutor

    from experiments.robustness_report import folder_manual_dir

    folder = Path(__file__).resolve().parent.parent / "data_builders" / "aflw2000_3d" / "dummy_data" / "AFLW2000"
    with ThreadPoolExecutor(20) as pool:
        got = list(pool.map(lambda _: folder_manual_dir(folder, tmp_path / "out"), range(20)))
    assert len(set(got)) == 1 and (got[0][0] / "AFLW2000").resolve() == folder.resolve()
