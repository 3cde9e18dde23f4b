"""Synthetic renderer, world sampling, RGB-D recordings and the default occluder library."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from hpe_jax.synthetic import head as head_model
from hpe_jax.synthetic import world
from hpe_jax.synthetic.render import DEFAULT_SIZE, Scene, dataset_camera, render


def test_render_example_outputs_and_determinism():
    a = world.render_example(3, "train", 5)
    b = world.render_example(3, "train", 5)
    c = world.render_example(3, "train", 6)
    r = a.rendering
    assert r.image.shape == (DEFAULT_SIZE, DEFAULT_SIZE, 3) and r.image.dtype == np.uint8
    assert r.depth.dtype == np.float32 and r.face_mask.dtype == bool
    assert a.rendering.image.tobytes() == b.rendering.image.tobytes() and a.rendering.pose == b.rendering.pose
    assert a.rendering.image.tobytes() != c.rendering.image.tobytes()
    # Face box = bounding box of the face mask, x1/y1 exclusive.
    ys, xs = np.nonzero(r.face_mask)
    np.testing.assert_array_equal(r.face_box, [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    assert (r.depth[~r.head_mask] == 0).all() and (r.depth[r.head_mask] > 0.5).all()
    assert not np.isin(r.label[r.face_mask], [head_model.HAIR, head_model.EAR, head_model.NECK]).any()


def test_background_is_textured_and_face_box_covers_a_realistic_fraction():
    sizes = []
    for i in range(30):
        r = world.render_example(0, "train", i).rendering
        bg = r.image[~r.head_mask].astype(float)
        assert bg.std(0).mean() > 3  # not flat
        sizes.append(max(r.face_box[2] - r.face_box[0], r.face_box[3] - r.face_box[1]) / DEFAULT_SIZE)
    assert 0.25 < np.median(sizes) < 0.55, np.median(sizes)


def test_depth_nearer_is_smaller_nose_in_front_of_eyes():
    ident = head_model.sample_identity(np.random.default_rng(2))
    r = render(ident, head_model.Expression(), (0, 0, 0), Scene(), dataset_camera(96))
    nose = r.landmarks[3].astype(int)
    eye = r.landmarks[0].astype(int)
    assert r.depth[nose[1], nose[0]] < r.depth[eye[1], eye[0]] - 0.01
    # The face's depth matches the head placement (0.8 m).
    assert 0.65 < r.depth[r.face_mask].mean() < 0.8


def test_pose_distribution_inside_bins_and_wide_yaw():
    rng = np.random.default_rng(0)
    poses = np.array([world.sample_pose(rng) for _ in range(3000)])
    assert (np.abs(poses) < 99).all()
    assert (np.abs(poses) <= np.array(world.POSE_LIMIT)).all()
    sd = poses.std(0)
    assert sd[0] > 30 and sd[0] > 2 * sd[1] and sd[1] > sd[2] > 5
    assert np.abs(poses.mean(0)).max() < 2.0


def test_identity_pools_are_disjoint_between_splits():
    train = {world.render_example(0, "train", i).identity_key for i in range(60)}
    test = {world.render_example(0, "test", i).identity_key for i in range(60)}
    assert train and test and not train & test
    assert world.identity(0, "train", 3) != world.identity(0, "test", 3)
    assert world.identity(0, "train", 3) == world.identity(0, "train", 3)
    with pytest.raises(ValueError, match="unknown split"):
        world.render_example(0, "validation", 0)


def test_recording_format_read_by_the_project_reader(tmp_path):
    from hpe_jax.occlusion.recording import open_recording
    from hpe_jax.synthetic.recordings import write_synthetic_recording

    d = write_synthetic_recording(tmp_path / "rec", occluder_kind="spoon", num_frames=3, seed=4, size=(160, 120))
    rec = open_recording(d)
    frames = list(rec.frames())
    assert [f[0] for f in frames] == ["0000", "0001", "0002"]
    boxes = json.loads((d / "face_boxes.json").read_text())
    intr = json.loads((d / "intrinsics.json").read_text())
    assert set(intr) == {"fx", "fy", "cx", "cy", "width", "height"} and intr["width"] == 160
    for fid, rgb, depth in frames:
        assert rgb.shape == (120, 160, 3) and depth.dtype == np.uint16
        assert (depth > 0).all()  # no noise: the wall is everywhere behind the head
        gt = cv2.imread(str(d / f"{fid}_occluder_mask.png"), cv2.IMREAD_UNCHANGED)
        assert gt.dtype == np.uint8 and set(np.unique(gt)) <= {0, 255}
        x0, y0, x1, y1 = boxes[fid]
        face_depth = np.median(depth[y0:y1, x0:x1][depth[y0:y1, x0:x1] < 1200])
        if fid == "0000":
            assert gt.max() == 0
        else:
            assert (gt > 0).sum() > 20
            assert np.median(depth[gt > 0]) < face_depth - 20  # the object is in front of the face (mm)
    again = write_synthetic_recording(tmp_path / "rec2", occluder_kind="spoon", num_frames=3, seed=4, size=(160, 120))
    assert (d / "0002_depth.png").read_bytes() == (again / "0002_depth.png").read_bytes()


def test_kinect_noise_adds_holes_quantisation_and_flying_pixels(tmp_path):
    from hpe_jax.synthetic.recordings import write_synthetic_recording

    clean = write_synthetic_recording(tmp_path / "a", occluder_kind="hand", num_frames=2, seed=1, size=(160, 120))
    noisy = write_synthetic_recording(
        tmp_path / "b", occluder_kind="hand", num_frames=2, seed=1, size=(160, 120), noise="kinect"
    )
    dc = cv2.imread(str(clean / "0001_depth.png"), cv2.IMREAD_UNCHANGED).astype(int)
    dn = cv2.imread(str(noisy / "0001_depth.png"), cv2.IMREAD_UNCHANGED).astype(int)
    assert (dn == 0).sum() > 20 and (dc == 0).sum() == 0
    both = (dn > 0) & (dc > 0)
    err = np.abs(dn - dc)[both]
    assert 0 < np.median(err) < 15  # mm-level axial noise at ~0.7 m
    assert (err > 100).sum() > 5  # flying pixels / outliers
    assert json.loads((noisy / "recording.json").read_text())["noise"]["quant_coeff"] > 0


def test_recording_bad_arguments_leave_nothing(tmp_path):
    from hpe_jax.synthetic.recordings import write_synthetic_recording

    with pytest.raises(ValueError, match="unknown occluder kind 'fork'"):
        write_synthetic_recording(tmp_path / "x", occluder_kind="fork", num_frames=3, seed=0)
    with pytest.raises(ValueError, match=">= 2 frames"):
        write_synthetic_recording(tmp_path / "x", occluder_kind="cup", num_frames=1, seed=0)
    with pytest.raises(ValueError, match="noise must be"):
        write_synthetic_recording(tmp_path / "x", occluder_kind="cup", num_frames=2, seed=0, noise="loud")
    assert list(tmp_path.iterdir()) == []


def test_default_library_kinds_cache_and_determinism(tmp_path, monkeypatch):
    from hpe_jax.occlusion import default_library as occluder_library

    monkeypatch.setattr(occluder_library, "RECORDINGS_PER_KIND", 1)
    monkeypatch.setattr(occluder_library, "FRAMES_PER_RECORDING", 3)
    a = occluder_library.default_library(tmp_path / "a")
    assert a.kinds() == sorted(["spoon", "hand", "cup", "scarf", "sunglasses", "gripper"])
    assert a.source["cutter"].endswith("extract_recording")
    b = occluder_library.default_library(tmp_path / "b")
    assert a.content_hash == b.content_hash
    mtime = (tmp_path / "a" / "manifest.json").stat().st_mtime_ns
    assert occluder_library.default_library(tmp_path / "a").content_hash == a.content_hash  # cached, not rebuilt
    assert (tmp_path / "a" / "manifest.json").stat().st_mtime_ns == mtime
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp dirs left
