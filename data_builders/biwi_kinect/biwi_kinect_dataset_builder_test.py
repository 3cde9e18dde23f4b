"""BIWI Kinect builder on its dummy data (true formats, written by dummy_data/make_dummy_data.py)."""

from __future__ import annotations

import shutil
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from benchmarks.official_tree import fabricate_official_biwi
from data_builders.biwi_kinect import biwi_kinect_dataset_builder as mod
from hpe_jax.data import biwi, crops
from hpe_jax.data.errors import DataError
from hpe_jax.data.images import decode_image
from tests.helpers.release import build_and_read, load_dummy_generator, tiny_library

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
    assert ids["test_01_05"] == sorted(s["id"] for s in GEN.expected() if 1 <= int(s["seq"]) <= 5)
    assert {i[:2] for i in ids["test_01_05"]} == {"01", "02", "05"} and len(ids["test_01_05"]) < len(ids["test"])
    assert ids["train70"] == [i for i in ids["test"] if i[:2] in mod.TRAIN70_SEQUENCES]
    assert ids["test30"] == [i for i in ids["test"] if i[:2] in mod.TEST30_SEQUENCES]
    assert ids["train70"] and ids["test30"] and sorted(ids["train70"] + ids["test30"]) == ids["test"]


def derived_box(s):
    """Independent projection: rgb = R c + t, pinhole with the rgb.cal intrinsics, 150 x 180 mm around it."""
    u, v, z = GEN.project_rgb(s["centre"])
    hx, hy = GEN.RGB_K[0, 0] * 75.0 / z, GEN.RGB_K[1, 1] * 90.0 / z
    return [u - hx, v - hy, u + hx, v + hy]


def test_labels_and_face_box(clean):
    want = {s["id"]: s for s in GEN.expected()}
    for ex in clean["test"]:
        s = want[ex["id"]]
        np.testing.assert_allclose([ex["yaw"], ex["pitch"], ex["roll"]], [s["yaw"], s["pitch"], s["roll"]], atol=1e-3)
        np.testing.assert_allclose(ex["face_box"], derived_box(s), rtol=1e-5)
        assert 60 < ex["face_box"][2] - ex["face_box"][0] < 110  # a face at ~1 m, not a 200 mm head box
        assert ex["landmarks"].shape == (0, 2)
        assert ex["image"] == (DUMMY / "hpdb" / f"{ex['id']}_rgb.png").read_bytes()


def test_depth_bin_reader_roundtrip():
    s = GEN.expected()[0]
    data = (DUMMY / "hpdb" / f"{s['id']}_depth.bin").read_bytes()
    np.testing.assert_array_equal(biwi.read_depth_bin(data), GEN.frame_depth(s))
    with pytest.raises(DataError, match="truncated depth"):
        biwi.read_depth_bin(data[:-7], "x_depth.bin")


def test_calibration_reader():
    cal = biwi.parse_calibration((DUMMY / "hpdb" / "01" / "rgb.cal").read_text())
    np.testing.assert_allclose(cal.intrinsics, GEN.RGB_K)
    np.testing.assert_allclose(cal.rotation, GEN.RGB_R)
    np.testing.assert_allclose(cal.translation, GEN.RGB_T)
    with pytest.raises(DataError, match="bad.cal: expected"):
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
    with pytest.raises(DataError, match=r"02/frame_00003_rgb\.png: truncated PNG"):
        build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)
    png.unlink()
    with pytest.raises(DataError, match=r"02/frame_00003_pose\.txt: has no matching"):
        build_and_read(mod.Builder, tmp_path / "tfds2", "clean", manual)


def test_occluded_keeps_ids_and_labels(clean, tmp_path):
    lib = tiny_library(tmp_path / "lib")
    occ = build_and_read(mod.Builder, tmp_path / "tfds", "spoon_level_6", DUMMY, lib)
    for split in ("test", "train70", "test30"):
        assert [e["id"] for e in occ[split]] == [e["id"] for e in clean[split]]
    for o, c in zip(occ["test"], clean["test"]):
        assert (o["yaw"], o["pitch"], o["roll"]) == (c["yaw"], c["pitch"], c["roll"])
        assert o["image"][:2] == b"\xff\xd8" and o["occluder"] == "spoon_0"


def test_face_box_file_overrides_the_derived_box(tmp_path, monkeypatch):
    manual = tmp_path / "manual"
    shutil.copytree(DUMMY / "hpdb", manual / "hpdb")
    listed = {"01/frame_00004": (250.0, 180.0, 90.0, 110.0), "05/frame_00012": (300.5, 200.0, 80.0, 96.0)}
    np.savez(
        manual / mod.FACE_BOX_FILE,
        images=np.array([f"{k}_rgb.png" for k in listed]),
        bbox=np.array(list(listed.values())),
    )
    monkeypatch.delenv(mod.FACE_BOX_FILE_ENV, raising=False)
    got = {e["id"]: e for e in build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)["test"]}
    want = {s["id"]: s for s in GEN.expected()}
    for ex_id, ex in got.items():
        if ex_id in listed:
            x, y, w, h = listed[ex_id]
            np.testing.assert_allclose(ex["face_box"], [x, y, x + w, y + h])
        else:
            np.testing.assert_allclose(ex["face_box"], derived_box(want[ex_id]), rtol=1e-5)
    monkeypatch.setenv(mod.FACE_BOX_FILE_ENV, str(tmp_path / "missing.npz"))
    with pytest.raises(DataError, match=r"missing\.npz: \$HPE_BIWI_FACE_BOXES names no file"):
        mod.face_box_file_boxes(manual)
    np.savez(tmp_path / "bad.npz", images=np.array(["01/frame_00003_rgb.png"]), bbox=np.zeros((1, 3)))
    with pytest.raises(DataError, match=r"bad\.npz: 'bbox' must be \[N, 4\]"):
        biwi.read_face_box_file(tmp_path / "bad.npz")


def test_biwi_eval_crop_is_hopenets_rule_and_square():
    spec = crops.eval_spec_for("biwi_kinect/clean:test_01_05", crops.CropSpec(image_size=32))
    assert (spec.eval_k, spec.eval_margins, spec.eval_square) == (0.35, (0.6, 1.0, 0.6, 0.6), True)
    assert crops.eval_spec_for("aflw2000_3d/clean:test", crops.CropSpec()) == crops.CropSpec()
    # Hopenet's BIWI rule by hand on a 100 x 120 box, then the central square of the shorter side.
    x0, y0, x1, y1 = 100.0, 100.0, 200.0, 220.0
    x0 -= 0.6 * 0.35 * 100.0
    y0 -= 0.35 * 120.0
    x1 += 0.6 * 0.35 * (x1 - x0)
    y1 += 0.6 * 0.35 * (y1 - y0)
    side, cx, cy = min(x1 - x0, y1 - y0), (x0 + x1) / 2, (y0 + y1) / 2
    want = [cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2]
    np.testing.assert_allclose(crops.eval_box([100, 100, 200, 220], spec), want)
    # No squashing: a circle in the image stays a circle in the crop.
    img = np.zeros((400, 400, 3), np.uint8)
    cv2.circle(img, (int(round(cx)), int(round(cy))), 50, (255, 255, 255), -1)
    mask = crops.eval_crop(img, [100, 100, 200, 220], spec)[..., 0] > 127
    ys, xs = np.nonzero(mask)
    assert abs((xs.max() - xs.min()) - (ys.max() - ys.min())) <= 1


def test_occluded_recorded_pastes_recorded_occluders(clean, tmp_path):
    from hpe_jax.occlusion.library import Occluder, write_library

    bar = np.zeros((10, 40, 4), np.uint8)  # recorded over the lower half of a 40 x 40 face box
    bar[..., :3], bar[..., 3] = (20, 200, 20), 255
    meta = {"face_box": [0, 0, 40, 40], "crop_box": [0, 25, 40, 35]}
    lib = write_library(tmp_path / "lib", [Occluder("bar_0", "bar", bar, meta)])
    occ = build_and_read(mod.Builder, tmp_path / "tfds", "occluded_recorded", DUMMY, lib)
    assert [e["id"] for e in occ["test_01_05"]] == [e["id"] for e in clean["test_01_05"]]
    for o in occ["test"]:
        assert o["occluder"] == "bar_0" and 0.1 < o["occluded_fraction"] < 0.5
        x0, y0, x1, y1 = o["face_box"]
        image = decode_image(o["image"], o["id"])
        u, v = int((x0 + x1) / 2), int(y0 + 0.75 * (y1 - y0))  # the bar's recorded place: 25-35 of 40
        assert image[v, u, 1] > 150 and image[v, u, 0] < 80, o["id"]


def test_official_configs_read_faces_biwi_wide_with_the_notebooks_euler_angles(tmp_path):
    """Sequences 01-05, each natsorted, concatenated; pose through the notebook's formula on the
    transposed matrix (the fabricator writes the rotations with scipy, independently)."""
    samples = fabricate_official_biwi(
        tmp_path / "manual",
        DUMMY / "hpdb",
        per_sequence=3,
        configs=["official", "official_occluded", "official_spoon_level_1"],
    )
    assert [c.name for c in mod.Builder.BUILDER_CONFIGS][-8:] == (
        ["official", "official_occluded"] + [f"official_spoon_level_{k}" for k in range(1, 7)]
    )
    by_id = {s.id: s for s in samples}
    for config in ("official", "official_occluded", "official_spoon_level_1"):
        splits = build_and_read(mod.Builder, tmp_path / "tfds", config, tmp_path / "manual")
        assert list(splits) == ["test"]
        assert sorted(by_id) == [e["id"] for e in splits["test"]]
        for ex in splits["test"]:
            s = by_id[ex["id"]]
            assert ex["image"] == s.images[config].read_bytes()
            np.testing.assert_allclose([ex["yaw"], ex["pitch"], ex["roll"]], s.angles, atol=1e-3)
