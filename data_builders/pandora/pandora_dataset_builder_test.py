"""Pandora builder (generic labels.csv layout) on its dummy data."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from data_builders.pandora import pandora_dataset_builder as mod
from hpe_jax.data.errors import DataError
from tests.helpers.release import build_and_read, load_dummy_generator

DUMMY = Path(__file__).parent / "dummy_data"


GEN = load_dummy_generator(DUMMY, "pandora_dummy")


def test_build_reads_labels_and_keeps_bytes(tmp_path):
    assert [c.name for c in mod.Builder.BUILDER_CONFIGS] == ["clean"]
    got = build_and_read(mod.Builder, tmp_path / "tfds", "clean", DUMMY)
    assert list(got) == ["test"]
    want = {s["id"]: s for s in GEN.expected()}
    assert [e["id"] for e in got["test"]] == sorted(want)
    for ex in got["test"]:
        s = want[ex["id"]]
        np.testing.assert_allclose([ex["yaw"], ex["pitch"], ex["roll"]], [s["yaw"], s["pitch"], s["roll"]])
        np.testing.assert_allclose(ex["face_box"], s["box"])
        assert ex["landmarks"].shape == (0, 2)
        assert ex["image"] == (DUMMY / "pandora" / s["file"]).read_bytes()


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda t: t.replace("id,file,", "name,file,"), "header must be"),
        (lambda t: t.replace("25.5", "abc"), r"labels\.csv:3: non-numeric"),
        (lambda t: t.replace("52.0,22.0,112.0", "152.0,22.0,112.0"), r"labels\.csv:3: .*x0<x1"),
        (lambda t: t.replace("000011,frames", "000010,frames"), r"labels\.csv:3: empty or duplicate id"),
    ],
)
def test_bad_labels_name_the_line(tmp_path, edit, match):
    manual = tmp_path / "manual"
    shutil.copytree(DUMMY / "pandora", manual / "pandora")
    labels = manual / "pandora" / "labels.csv"
    labels.write_text(edit(labels.read_text()))
    with pytest.raises(DataError, match=match):
        build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)


def test_missing_frame_is_named(tmp_path):
    manual = tmp_path / "manual"
    shutil.copytree(DUMMY / "pandora", manual / "pandora")
    (manual / "pandora" / GEN.SAMPLES[2][1]).unlink()
    with pytest.raises(DataError, match="000003_RGB.jpg: cannot read"):
        build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)
