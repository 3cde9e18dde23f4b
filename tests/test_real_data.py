"""The real-dataset builders on real release files from ../shared (skipped when absent).

Labels are checked against an independent reading of each .mat (scipy.io.loadmat here, not the
builders' code).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from data_builders.aflw2000_3d import aflw2000_3d_dataset_builder as aflw
from data_builders.the300w_lp_occluded import the300w_lp_occluded_dataset_builder as w300lp
from hpe_jax.data.errors import DataError
from hpe_jax.data.images import decode_image
from hpe_jax.evaluation.metrics import in_range_mask
from tests.helpers.release import build_and_read


def _independent_labels(mat_path: Path, drop_missing: bool):
    m = scipy.io.loadmat(str(mat_path))
    pitch, yaw, roll = np.degrees(m["Pose_Para"][0, :3])
    pts = m["pt2d"].T.astype(np.float64)
    if drop_missing:
        pts[(pts[:, 0] <= 0) | (pts[:, 1] <= 0)] = -1.0
    return np.array([yaw, pitch, roll]), pts


def _link_into(folder: Path, files) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for f in files:
        os.symlink(f, folder / f.name)


@pytest.fixture(scope="module")
def aflw_built(aflw_sample, tmp_path_factory):
    manual = tmp_path_factory.mktemp("manual")
    _link_into(manual / "AFLW2000", sorted(aflw_sample.iterdir()))
    return build_and_read(aflw.Builder, tmp_path_factory.mktemp("tfds"), "clean", manual)["test"]


def test_aflw2000_labels_equal_the_mat_files(aflw_sample, aflw_built):
    stems = sorted(p.stem for p in aflw_sample.glob("*.mat"))
    assert [e["id"] for e in aflw_built] == stems and len(stems) == 120
    for ex in aflw_built:
        pose, pts = _independent_labels(aflw_sample / f"{ex['id']}.mat", drop_missing=True)
        np.testing.assert_allclose([ex["yaw"], ex["pitch"], ex["roll"]], pose, atol=1e-4)
        assert ex["landmarks"].shape == (21, 2)  # AFLW2000-3D's pt2d is 2 x 21
        np.testing.assert_allclose(ex["landmarks"], pts, atol=1e-3)
        present = pts[pts[:, 0] > 0]
        x0, y0, x1, y1 = ex["face_box"]
        assert np.all((present >= np.array([x0, y0]) - 1e-3) & (present <= np.array([x1, y1]) + 1e-3))
        np.testing.assert_allclose(ex["face_box"], [*present.min(0), *present.max(0)], atol=1e-3)
        assert ex["image"] == (aflw_sample / f"{ex['id']}.jpg").read_bytes()


def test_aflw2000_filter_keeps_exactly_the_in_range_ones(aflw_sample, aflw_built):
    angles = np.array([[e["yaw"], e["pitch"], e["roll"]] for e in aflw_built])
    independent = []
    for ex in aflw_built:
        pose, _ = _independent_labels(aflw_sample / f"{ex['id']}.mat", drop_missing=True)
        independent.append(all(-99.0 <= a < 99.0 for a in pose))
    assert sum(independent) == 110
    assert in_range_mask(angles).tolist() == independent


def test_300w_lp_sample_parses_the_same_way(w300lp_sample, tmp_path):
    # The sample is one IBUG face; the builder wants all four subsets, so each gets a renamed link to it.
    jpg, mat = w300lp_sample / "IBUG_image_008_1_0.jpg", w300lp_sample / "IBUG_image_008_1_0.mat"
    manual = tmp_path / "manual"
    for subset in w300lp.SUBSETS:
        folder = manual / "300W_LP" / subset
        folder.mkdir(parents=True)
        name = "IBUG_image_008_1_0" if subset == "IBUG" else f"{subset}_copy_0"
        os.symlink(jpg, folder / f"{name}.jpg")
        os.symlink(mat, folder / f"{name}.mat")
    got = build_and_read(w300lp.Builder, tmp_path / "tfds", "clean", manual)["train"]
    assert "IBUG/IBUG_image_008_1_0" in [e["id"] for e in got] and len(got) == 4
    pose, pts = _independent_labels(mat, drop_missing=False)
    for ex in got:
        np.testing.assert_allclose([ex["yaw"], ex["pitch"], ex["roll"]], pose, atol=1e-4)
        assert ex["landmarks"].shape == (68, 2)
        np.testing.assert_allclose(ex["landmarks"], pts, atol=1e-3)
        np.testing.assert_allclose(ex["face_box"], [*pts.min(0), *pts.max(0)], atol=1e-3)
        assert ex["image"] == jpg.read_bytes()


def test_real_jpegs_pass_the_truncation_check(aflw_sample, w300lp_sample):
    for f in [*sorted(aflw_sample.glob("*.jpg")), *w300lp_sample.glob("*.jpg")]:
        img = decode_image(f.read_bytes(), str(f))
        assert img.ndim == 3 and img.shape[2] == 3
        with pytest.raises(DataError, match="truncated JPEG"):
            decode_image(f.read_bytes()[:-100], str(f))
