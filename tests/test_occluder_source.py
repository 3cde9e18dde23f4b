"""Where pasted occluders come from: the paper preset names its library, a run builds with the library
its config names, a built set records it (a change rebuilds), and the dry-run prints it."""

from __future__ import annotations

import json
import os
import re
import types
from pathlib import Path

import pytest

from hpe_jax.builds import datasets
from hpe_jax.data import occluder_source
from hpe_jax.data.occluder_source import OCCLUDER_LIBRARY_ENV
from hpe_jax.training.configs import get_config

PAPER_TEACHER = {"teacher_checkpoint": "workdir/hopenet"}  # validation does not open it


@pytest.fixture(autouse=True)
def no_library_env(monkeypatch):
    monkeypatch.delenv(OCCLUDER_LIBRARY_ENV, raising=False)


def test_the_paper_preset_refuses_to_paste_the_synthetic_library_on_real_faces_unasked():
    with pytest.raises(
        ValueError,
        match=r"paper_raw preset pastes occluders on real faces \(the300w_lp_occluded/"
        r"occluded_recorded:train.*occluder_library=synthetic",
    ):
        get_config("paper_raw", **PAPER_TEACHER).check_occluders()
    assert (
        get_config("paper_raw", occluder_library="synthetic", **PAPER_TEACHER).check_occluders().occluder_library
        == "synthetic"
    )
    official = dict(
        train_sets=("the300w_lp_occluded/official_occluded:train",),
        eval_sets=("aflw2000_3d/official_occluded:test", "aflw2000_3d/official:test"),
    )
    get_config("paper_raw", **official, **PAPER_TEACHER).check_occluders()  # the official folders paste nothing
    get_config("paper", **PAPER_TEACHER).check_occluders()  # the paper preset reads the official folders
    get_config("default").check_occluders()  # the synthetic world's own occluders


def test_a_named_library_must_exist_and_the_variable_counts_as_named_on_the_command_line(tmp_path, monkeypatch):
    from hpe_jax.training.config_args import parse_overrides

    with pytest.raises(ValueError, match=f"occluder_library={tmp_path / 'none'}: no such directory"):
        get_config("paper_raw", occluder_library=str(tmp_path / "none"), **PAPER_TEACHER).check_occluders()
    with pytest.raises(ValueError, match=f"occluder_library={tmp_path}: no manifest.json: not an occluder library"):
        get_config("paper_raw", occluder_library=str(tmp_path), **PAPER_TEACHER).check_occluders()
    (tmp_path / "manifest.json").write_text("{}")
    monkeypatch.setenv(OCCLUDER_LIBRARY_ENV, str(tmp_path))
    assert parse_overrides([]) == {"occluder_library": str(tmp_path)}  # the command reads the variable
    get_config("paper_raw", **parse_overrides([]), **PAPER_TEACHER).check_occluders()
    assert parse_overrides(["occluder_library=synthetic"]) == {"occluder_library": "synthetic"}  # named wins
    with pytest.raises(ValueError, match="no occluder library is named"):  # the library code reads none
        get_config("paper_raw", **PAPER_TEACHER).check_occluders()


def test_which_sets_paste_and_what_the_plan_says(tmp_path):
    assert occluder_source.pastes_on_real_faces("aflw2000_3d/spoon_level_3:test")
    assert not occluder_source.pastes_on_real_faces("aflw2000_3d/official_spoon_level_3:test")
    assert not occluder_source.pastes_on_real_faces("synthetic_heads/occluded:test")
    assert not occluder_source.pastes_on_real_faces("aflw2000_3d/clean:test")
    say = occluder_source.describe
    assert say("aflw2000_3d/occluded:test", None) == "the synthetic default library (unasked)"
    assert say("aflw2000_3d/occluded:test", "synthetic") == "the synthetic default library"
    assert say("aflw2000_3d/occluded:test", str(tmp_path)) == f"the occluder library {tmp_path}"
    assert say("aflw2000_3d/official_occluded:test", None) == "the official release's images as they are"
    assert say("aflw2000_3d/clean:test", None) == "no occluders"


def test_the_library_is_resolved_once_and_passed_down_as_an_argument(tmp_path, monkeypatch):
    """Issues 40 and 51: the variable is read in one place (resolve_library, called where a command takes
    its arguments); below that the library is an argument (the builder's constructor), never an attribute set
    afterwards, and no code sets the variable."""
    monkeypatch.setenv(OCCLUDER_LIBRARY_ENV, "theirs")
    resolve = occluder_source.resolve_library
    assert resolve(str(tmp_path)) == str(tmp_path) and resolve("synthetic") == "synthetic"
    assert resolve(None) == str(Path("theirs").absolute())  # the user's default, made absolute
    monkeypatch.delenv(OCCLUDER_LIBRARY_ENV)
    assert resolve(None) is None
    assert occluder_source.library_dir("synthetic") is None and occluder_source.library_dir(None) is None
    root = Path(datasets.__file__).parent.parent.parent
    code = {
        f: f.read_text()
        for d in ("hpe_jax", "data_builders", "experiments", "benchmarks")
        for f in (root / d).rglob("*.py")
    }
    readers = sorted(
        f.name for f, text in code.items() if "OCCLUDER_LIBRARY_ENV" in text or 'HPE_OCCLUDER_LIBRARY"' in text
    )
    assert readers == ["occluder_source.py"], readers
    assert not [
        f for f, text in code.items() if "os.environ[OCCLUDER_LIBRARY_ENV]" in text or "setenv(OCCLUDER" in text
    ]
    assert not [f for f, text in code.items() if re.search(r"builder\.occluder_library\s*=", text)]


def test_a_set_built_with_another_occluder_library_is_stale(tmp_path):
    manual, built, lib = tmp_path / "manual", tmp_path / "built", tmp_path / "lib"
    for d in (manual, built, lib):
        d.mkdir()
    (manual / "a.jpg").write_bytes(b"x")
    (lib / "manifest.json").write_text("{}")
    record = datasets.build_record(manual, True, None)  # built with the synthetic library
    (built / datasets.SOURCE_RECORD).write_text(json.dumps(record))
    builder = types.SimpleNamespace(data_dir=str(built))
    assert datasets.source_changed(builder, manual, True, None) is None
    why = datasets.source_changed(builder, manual, True, str(lib))
    assert why == f"its occluders were pasted from synthetic; this run pastes from {lib}"
    assert datasets.source_changed(builder, manual, False, None) is None  # a clean set pastes nothing


def test_a_build_pastes_from_the_library_it_is_given(tmp_path, monkeypatch):
    """The library passed to open_source is the one the examples carry, whatever the variable says."""
    from tests.helpers.release import tiny_library

    raw = tmp_path / "manual"
    raw.mkdir()
    (raw / "aflw2000_3d").symlink_to(Path(__file__).resolve().parent.parent / "data_builders/aflw2000_3d/dummy_data")
    monkeypatch.setenv("HPE_MANUAL_DIR", str(raw))
    monkeypatch.setenv(OCCLUDER_LIBRARY_ENV, str(tmp_path / "not_a_library"))
    lib = tiny_library(tmp_path / "lib")
    src = datasets.open_source("aflw2000_3d/occluded:test", tmp_path / "tfds", occluder_library=str(lib))
    names = {src[i]["occluder"].decode() for i in range(len(src))}
    assert names <= {"spoon_0", "cup_0"} and names, names
    assert os.environ[OCCLUDER_LIBRARY_ENV] == str(tmp_path / "not_a_library")  # left as it was


def test_a_paper_sweep_without_a_library_fails_before_anything_is_built(tmp_path, capsys):
    from experiments.beta_sweep import main

    assert (
        main(
            [
                "--preset",
                "paper_raw",
                "--workdir",
                str(tmp_path),
                "--dry-run",
                "--set",
                f"teacher_checkpoint={tmp_path / 'hopenet'}",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: invalid config: the paper_raw preset pastes occluders"), err


def test_the_dry_run_prints_each_sets_occluders_the_augmentation_and_the_starting_weights(tmp_path):
    from experiments import grid
    from experiments.beta_sweep import SWEEP

    lines = []
    grid.run_sweep(SWEEP, "smoke", tmp_path, dry_run=True, out=lines.append)
    plan = "\n".join(lines)
    assert "synthetic_heads/clean_smoke:test" in plan or "clean" in plan
    assert "; occluders: the synthetic world's own occluders" in plan and "; occluders: no occluders" in plan
    assert "augmentation (every cell alike): the landmark box loosened (k in [0.2, 0.4)) squashed" in plan
    assert "flip 0.5" in plan
    assert "starting weights: " in plan and "angle decoding: " in plan
    assert not (tmp_path / "beta_sweep").exists()  # a plan builds and writes nothing


def test_a_study_keys_a_pasted_set_by_its_library(tmp_path):
    """A robustness / leaderboard cache entry of a set that pastes occluders is another library's miss."""
    from hpe_jax.harness.robustness import set_key
    from tests.helpers.release import tiny_library

    lib = str(tiny_library(tmp_path / "lib"))
    occluded = "aflw2000_3d/occluded:test"
    assert set_key(occluded, None, None) == set_key(occluded, None, "synthetic")
    assert set_key(occluded, None, lib) != set_key(occluded, None, None)
    assert set_key(occluded, "t", lib).startswith(f"{occluded}@t#")
    assert set_key("aflw2000_3d/clean:test", None, lib) == "aflw2000_3d/clean:test"  # pastes nothing
    assert set_key("synthetic_heads/occluded:test", "t", lib) == "synthetic_heads/occluded:test@t"
