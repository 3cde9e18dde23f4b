"""AFLW2000-3D builder on its dummy data (true formats, written by dummy_data/make_dummy_data.py)."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from benchmarks.official_tree import fabricate_official_aflw
from data_builders.aflw2000_3d import aflw2000_3d_dataset_builder as mod
from hpe_jax.data import mat_labels
from hpe_jax.data.errors import DataError
from hpe_jax.evaluation.metrics import in_range_mask
from tests.helpers.release import build_and_read, load_dummy_generator, tiny_library

DUMMY = Path(__file__).parent / "dummy_data"


GEN = load_dummy_generator(DUMMY, "aflw_dummy")


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return build_and_read(mod.Builder, tmp_path_factory.mktemp("tfds"), "clean", DUMMY)["test"]


def test_configs_and_split():
    names = [c.name for c in mod.Builder.BUILDER_CONFIGS]
    standard = ["clean", "occluded", "occluded_recorded"] + [f"spoon_level_{i}" for i in range(1, 7)]
    official_names = ["official", "official_occluded"] + [f"official_spoon_level_{i}" for i in range(1, 7)]
    assert names == standard + [f"{n}_hopenet_box" for n in standard] + official_names


def test_labels_equal_what_the_generator_wrote(clean):
    want = {s["id"]: s for s in GEN.expected()}
    assert [e["id"] for e in clean] == sorted(want)
    for ex in clean:
        s = want[ex["id"]]
        # Generator writes radians in (pitch, yaw, roll) order; the builder must return degrees (yaw, pitch, roll).
        np.testing.assert_allclose([ex["yaw"], ex["pitch"], ex["roll"]], [s["yaw"], s["pitch"], s["roll"]], atol=1e-4)
        lm = ex["landmarks"]
        assert lm.shape == (21, 2)
        np.testing.assert_allclose(lm[s["present"]], s["landmarks"][s["present"]], atol=1e-4)
        assert np.all(lm[~s["present"]] == -1.0)
        present = s["landmarks"][s["present"]]
        np.testing.assert_allclose(ex["face_box"], [*present.min(0), *present.max(0)], atol=1e-4)
        assert ex["occluded_fraction"] == 0.0 and ex["occluder"] == ""
        # pt3d_68's x, y rows, as written (3DDFA crops from them)
        pts = mat_labels.landmarks_from_mat(mat_labels.load_mat(DUMMY / "AFLW2000" / f"{ex['id']}.mat"), key="pt3d_68")
        assert ex["landmarks_68"].shape == (68, 2)
        np.testing.assert_allclose(ex["landmarks_68"], pts, atol=1e-4)


def test_clean_images_are_the_release_bytes(clean):
    for ex in clean:
        assert ex["image"] == (DUMMY / "AFLW2000" / f"{ex['id']}.jpg").read_bytes()


def test_all_examples_kept_and_filter_drops_out_of_range(clean):
    angles = np.array([[e["yaw"], e["pitch"], e["roll"]] for e in clean])
    assert len(clean) == len(GEN.SAMPLES)
    independent = [all(-99 <= v < 99 for v in s[1:]) for s in GEN.SAMPLES]
    assert in_range_mask(angles).tolist() == independent and not all(independent)


def test_reads_the_official_zip_in_place(tmp_path):
    manual = tmp_path / "manual"
    manual.mkdir()
    with zipfile.ZipFile(manual / "AFLW2000-3D.zip", "w") as z:
        for f in sorted((DUMMY / "AFLW2000").iterdir()):
            z.write(f, f"AFLW2000/{f.name}")
    from_zip = build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)["test"]
    assert [e["id"] for e in from_zip] == sorted(s["id"] for s in GEN.expected())
    assert from_zip[0]["image"] == (DUMMY / "AFLW2000" / f"{from_zip[0]['id']}.jpg").read_bytes()


def test_missing_manual_dir_names_it_and_the_instructions(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(DataError) as e:
        build_and_read(mod.Builder, tmp_path / "tfds", "clean", missing)
    assert str(missing) in str(e.value) and "MANUAL_DOWNLOAD_INSTRUCTIONS" in str(e.value)


def _broken_copy(tmp_path, name, damage) -> Path:
    manual = tmp_path / "manual"
    shutil.copytree(DUMMY / "AFLW2000", manual / "AFLW2000")
    path = manual / "AFLW2000" / name
    path.write_bytes(damage(path.read_bytes()))
    return manual


def test_truncated_mat_names_the_file_and_leaves_nothing(tmp_path):
    manual = _broken_copy(tmp_path, "image_fake2.mat", lambda b: b[: len(b) // 2])
    with pytest.raises(mat_labels.LabelFileError, match="image_fake2.mat"):
        build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)
    assert not list((tmp_path / "tfds").rglob("dataset_info.json"))
    assert not list((tmp_path / "tfds").rglob("*.array_record*"))


def test_corrupt_jpeg_names_the_file(tmp_path):
    manual = _broken_copy(tmp_path, "image_fake3.jpg", lambda b: b[: len(b) - 200])
    with pytest.raises(DataError, match=r"image_fake3\.jpg: truncated JPEG"):
        build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)


def test_jpeg_corrupt_in_the_middle_is_kept_and_counted_in_the_summary(tmp_path, caplog):
    def zero_middle(b):  # end marker intact: OpenCV decodes it with only a libjpeg warning
        m = len(b) // 2
        return b[:m] + bytes(300) + b[m + 300 :]

    manual = _broken_copy(tmp_path, "image_fake3.jpg", zero_middle)
    with caplog.at_level("WARNING"):
        got = build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)["test"]
    assert "image_fake3" in {e["id"] for e in got}
    summary = [r.getMessage() for r in caplog.records if "corrupt JPEGs" in r.getMessage()]
    assert len(summary) == 1 and f"1 of {len(got)} images" in summary[0] and "image_fake3.jpg" in summary[0]


def test_an_image_over_the_pixel_cap_is_skipped_and_named_and_the_build_goes_on(tmp_path, caplog):
    """Issue 33: a 1 kB JPEG declaring 30000 x 30000 pixels (5+ GB per decode) was kept by the builders."""
    from tests.helpers.bombs import jpeg_declaring

    manual = _broken_copy(tmp_path, "image_fake3.jpg", lambda b: jpeg_declaring(30000, 30000))
    with caplog.at_level("WARNING"):
        got = build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)["test"]
    ids = {e["id"] for e in got}
    assert "image_fake3" not in ids and len(ids) == len(list((manual / "AFLW2000").glob("*.jpg"))) - 1
    summary = [r.getMessage() for r in caplog.records if "over the pixel cap" in r.getMessage()]
    assert len(summary) == 1 and "skipped 1 image(s)" in summary[0] and "image_fake3.jpg" in summary[0], summary


def test_image_without_mat_names_it(tmp_path):
    manual = _broken_copy(tmp_path, "image_fake1.jpg", lambda b: b)
    (manual / "AFLW2000" / "image_fake1.mat").unlink()
    with pytest.raises(DataError, match=r"image_fake1\.jpg: has no matching \.mat"):
        build_and_read(mod.Builder, tmp_path / "tfds", "clean", manual)


def test_occluded_and_spoon_configs_keep_ids_and_labels(clean, tmp_path):
    lib = tiny_library(tmp_path / "lib")
    for config in ("occluded", "spoon_level_3"):
        occ = build_and_read(mod.Builder, tmp_path / config, config, DUMMY, lib)["test"]
        assert [e["id"] for e in occ] == [e["id"] for e in clean]
        for o, c in zip(occ, clean):
            assert (o["yaw"], o["pitch"], o["roll"]) == (c["yaw"], c["pitch"], c["roll"])
            np.testing.assert_array_equal(o["face_box"], c["face_box"])
            assert o["image"][:2] == b"\xff\xd8" and o["image"] != c["image"]
            assert o["occluder"] and 0.0 < o["occluded_fraction"] <= 1.0
            assert o["occluder"] in {"spoon_0", "cup_0"}  # from the library the builder is given
        if config.startswith("spoon"):
            assert {o["occluder"] for o in occ} == {"spoon_0"}


def test_hopenet_box_is_the_min_max_of_every_pt2d_entry_placeholders_included(clean, tmp_path):
    """Hopenet's datasets.AFLW2000: x_min = min(pt2d[0, :]) etc. over the raw entries, so a missing point's
    -1 (x) and 452 (y, when the generator wrote it) widen the box."""
    got = build_and_read(mod.Builder, tmp_path / "tfds", "clean_hopenet_box", DUMMY)["test"]
    assert [e["id"] for e in got] == [e["id"] for e in clean]
    widened = 0
    for ex, c in zip(got, clean):
        raw = mat_labels.read_pose_mat(DUMMY / "AFLW2000" / f"{ex['id']}.mat")["landmarks"]
        np.testing.assert_allclose(ex["face_box"], [raw[:, 0].min(), raw[:, 1].min(), raw[:, 0].max(), raw[:, 1].max()])
        widened += not np.allclose(ex["face_box"], c["face_box"])
        assert ex["image"] == c["image"] and np.array_equal(ex["landmarks"], c["landmarks"])
    assert widened  # some dummy samples have missing points: the two rules differ there


def test_hopenet_box_twin_keeps_its_twins_occluded_pixels(tmp_path):
    lib = tiny_library(tmp_path / "lib")
    a = build_and_read(mod.Builder, tmp_path / "a", "spoon_level_2", DUMMY, lib)["test"]
    b = build_and_read(mod.Builder, tmp_path / "b", "spoon_level_2_hopenet_box", DUMMY, lib)["test"]
    for x, y in zip(a, b):
        assert x["image"] == y["image"] and x["occluder"] == y["occluder"]


def test_official_configs_read_the_pre_cropped_layout(tmp_path):
    samples = fabricate_official_aflw(
        tmp_path / "manual",
        DUMMY / "AFLW2000",
        n=12,
        configs=["official", "official_occluded", "official_spoon_level_5"],
    )
    by_id = {s.id: s for s in samples}
    for config in ("official", "official_occluded", "official_spoon_level_5"):
        got = build_and_read(mod.Builder, tmp_path / "tfds", config, tmp_path / "manual")["test"]
        assert sorted(by_id) == [e["id"] for e in got]
        for ex in got:
            s = by_id[ex["id"]]
            assert ex["image"] == s.images[config].read_bytes()  # the release's bytes, nothing pasted
            np.testing.assert_allclose([ex["yaw"], ex["pitch"], ex["roll"]], s.angles, atol=1e-4)
            h, w = np.asarray(Image.open(s.images[config])).shape[:2]
            np.testing.assert_array_equal(ex["face_box"], [0, 0, w, h])  # already a face crop: the whole image
            assert ex["landmarks"].shape == (0, 2) and ex["occluder"] == ""
            assert ex["landmarks_68"].shape == (0, 2)


def test_official_count_mismatch_fails_the_build_naming_both_folders(tmp_path):
    fabricate_official_aflw(tmp_path / "manual", DUMMY / "AFLW2000", n=5, configs=["official"])
    (tmp_path / "manual" / "AFLW2000-3D" / "AFLW2000" / "image5.mat").unlink()
    with pytest.raises(
        DataError, match=r"AFLW2000_3D_Full_Faces holds 5 \.jpg images but .*AFLW2000 holds 4 \.mat labels"
    ):
        build_and_read(mod.Builder, tmp_path / "tfds", "official", tmp_path / "manual")
    assert not list((tmp_path / "tfds").rglob("dataset_info.json"))
