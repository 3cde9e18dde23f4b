"""BIWI Kinect builder on its dummy data (true formats, written by dummy_data/make_dummy_data.py)."""

from __future__ import annotations

import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest

from data_builders.biwi_kinect import biwi_kinect_dataset_builder as mod
from data_builders.testing import build_and_read, load_dummy_generator, tiny_library
from hpe_jax.data import biwi, sources

DUMMY = Path(__file__).parent / "dummy_data"


GEN = load_dummy_generator(DUMMY, "biwi_dummy")


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return build_and_read(mod.Builder, tmp_path_factory.mktemp("tfds"), "clean", DUMMY)


def test_hopenet_worked_example():
    r = [[0.621077, -0.147167, 0.769809], [-0.127124, 0.95029, 0.284233], [-0.773371, -0.274392, 0.571494]]
    np.testing.assert_allclose(biwi.hopenet_euler(r), [50.3368, 26.4435, 13.3306], atol=1e-3)


def test_published_split_is_the_seeded_one_and_disjoint_by_person():
    train, test = mod.sequence_split()
    assert (train, test) == (mod.TRAIN70_SEQUENCES, mod.TEST30_SEQUENCES)
    assert mod.sequence_split() == (train, test)  # deterministic
    assert len(train) == 17 and len(test) == 7 and not set(train) & set(test)
    assert set(train) | set(test) == {f"{i:02d}" for i in range(1, 25)}
    people = lambda seqs: {mod.SEQUENCE_SUBJECT[s] for s in seqs}  # noqa: E731
    assert not people(train) & people(test)
    assert mod.sequence_split(seed=1) != (train, test)  # the seed matters


def test_splits_by_sequence(clean):
    ids = {k: [e["id"] for e in v] for k, v in clean.items()}
    assert ids["test"] == sorted(s["id"] for s in GEN.expected())
    assert ids["train70"] == [i for i in ids["test"] if i[:2] in mod.TRAIN70_SEQUENCES]
    assert ids["test30"] == [i for i in ids["test"] if i[:2] in mod.TEST30_SEQUENCES]
    assert ids["train70"] and ids["test30"] and sorted(ids["train70"] + ids["test30"]) == ids["test"]


def test_labels_and_head_box(clean):
    want = {s["id"]: s for s in GEN.expected()}
    for ex in clean["test"]:
        s = want[ex["id"]]
        np.testing.assert_allclose([ex["yaw"], ex["pitch"], ex["roll"]], [s["yaw"], s["pitch"], s["roll"]], atol=1e-3)
        # Independent projection: rgb = R c + t, pinhole with the rgb.cal intrinsics.
        u, v, z = GEN.project_rgb(s["centre"])
        half = GEN.RGB_K[0, 0] * biwi.HEAD_BOX_HALF_MM / z
        np.testing.assert_allclose(ex["face_box"], [u - half, v - half, u + half, v + half], rtol=1e-5)
        assert ex["landmarks"].shape == (0, 2)
        assert ex["image"] == (DUMMY / "hpdb" / f"{ex['id']}_rgb.png").read_bytes()


def test_depth_bin_reader_roundtrip():
    s = GEN.expected()[0]
    data = (DUMMY / "hpdb" / f"{s['id']}_depth.bin").read_bytes()
    np.testing.assert_array_equal(biwi.read_depth_bin(data), GEN.frame_depth(s))
    with pytest.raises(sources.SourceError, match="truncated depth"):
        biwi.read_depth_bin(data[:-7], "x_depth.bin")


def test_calibration_reader():
    cal = biwi.parse_calibration((DUMMY / "hpdb" / "01" / "rgb.cal").read_text())
    np.testing.assert_allclose(cal.intrinsics, GEN.RGB_K)
    np.testing.assert_allclose(cal.rotation, GEN.RGB_R)
    np.testing.assert_allclose(cal.translation, GEN.RGB_T)
    with pytest.raises(sources.SourceError, match="bad.cal: expected"):
        biwi.parse_calibration("1 0 0\n0 1 0\n", "bad.cal")


def test_reads_the_official_tgz(tmp_path):
    manual = tmp_path / "manual"
    manual.mkdir()
    with tarfile.open(manual / "kinect_head_pose_db.tgz", "w:gz") as tar:
        tar.add(DUMMY / "hpdb", arcname="hpdb")
    got = build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)
    assert [e["id"] for e in got["test"]] == sorted(s["id"] for s in GEN.expected())


def test_pose_without_frame_and_corrupt_png_are_named(tmp_path):
    manual = tmp_path / "manual"
    shutil.copytree(DUMMY / "hpdb", manual / "hpdb")
    png = manual / "hpdb" / "02" / "frame_00003_rgb.png"
    png.write_bytes(png.read_bytes()[:500])
    with pytest.raises(sources.SourceError, match=r"02/frame_00003_rgb\.png: truncated PNG"):
        build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)
    png.unlink()
    with pytest.raises(sources.SourceError, match=r"02/frame_00003_pose\.txt: has no matching"):
        build_and_read(mod.Builder, tmp_path / "tfds2", "clean", manual)


@pytest.mark.skipif(not sources.superimpose_available(), reason="superimpose not available")
def test_occluded_keeps_ids_and_labels(clean, tmp_path, monkeypatch):
    monkeypatch.setenv(sources.OCCLUDER_LIBRARY_ENV, str(tiny_library(tmp_path / "lib")))
    occ = build_and_read(mod.Builder, tmp_path / "tfds", "spoon_level_6", DUMMY)
    for split in ("test", "train70", "test30"):
        assert [e["id"] for e in occ[split]] == [e["id"] for e in clean[split]]
    for o, c in zip(occ["test"], clean["test"]):
        assert (o["yaw"], o["pitch"], o["roll"]) == (c["yaw"], c["pitch"], c["roll"])
        assert o["image"][:2] == b"\xff\xd8" and o["occluder"] == "spoon_0"
