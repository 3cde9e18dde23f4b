"""Recording readers: frame directories, .npz, BIWI Kinect (depth.bin + .cal), and their errors."""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest

from hpe_jax.core.pose import Camera
from hpe_jax.occlusion.recording import (
    RecordingError,
    open_recording,
    read_biwi_calibration,
    read_biwi_depth,
    register_depth,
)


def write_biwi_depth(path, depth):
    """Independent BIWI encoder: int32 w, h, then (int32 #zeros, int32 #nonzeros, int16 values...) runs."""
    h, w = depth.shape
    flat = depth.reshape(-1).astype(np.int64)
    out = [struct.pack("<ii", w, h)]
    i = 0
    while i < flat.size:
        j = i
        while j < flat.size and flat[j] == 0:
            j += 1
        k = j
        while k < flat.size and flat[k] != 0:
            k += 1
        out.append(struct.pack("<ii", j - i, k - j))
        out.append(struct.pack(f"<{k - j}h", *flat[j:k]))
        i = k
    path.write_bytes(b"".join(out))


def write_biwi_cal(path, K, R=np.eye(3), T=np.zeros(3), size=(64, 48)):
    rows = [" ".join(f"{v:g}" for v in r) for r in K]
    rows += ["", "0 0 0 0", ""] + [" ".join(f"{v:g}" for v in r) for r in R]
    rows += ["", " ".join(f"{v:g}" for v in T), "", f"{size[0]} {size[1]}"]
    path.write_text("\n".join(rows) + "\n")


def random_depth(rng, h=48, w=64):
    d = rng.integers(400, 4000, (h, w)).astype(np.uint16)
    d[rng.random((h, w)) < 0.3] = 0
    d[0, :5] = 0  # leading zero run
    d[-1, -7:] = 0  # trailing zero run
    d[10] = 1234  # a full row
    return d


def write_frame_dir(d, n=3, size=(64, 48), rng=None):
    rng = rng or np.random.default_rng(0)
    d.mkdir(parents=True, exist_ok=True)
    frames = []
    for i in range(n):
        rgb = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
        depth = random_depth(rng, size[1], size[0])
        cv2.imwrite(str(d / f"{i:04d}_rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(d / f"{i:04d}_depth.png"), depth)
        frames.append((rgb, depth))
    return frames


# ----------------------------------------------------------------------------- BIWI depth.bin


def test_biwi_depth_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    for shape in [(48, 64), (1, 9), (5, 3)]:
        d = random_depth(rng, *shape) if shape[0] > 10 else rng.integers(0, 2, shape).astype(np.uint16) * 777
        write_biwi_depth(tmp_path / "x.bin", d)
        back = read_biwi_depth(tmp_path / "x.bin")
        assert back.dtype == np.uint16 and np.array_equal(back, d)


def test_biwi_depth_truncated_or_corrupt(tmp_path):
    d = random_depth(np.random.default_rng(2))
    write_biwi_depth(tmp_path / "x.bin", d)
    data = (tmp_path / "x.bin").read_bytes()
    (tmp_path / "cut.bin").write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match=r"cut\.bin: truncated"):
        read_biwi_depth(tmp_path / "cut.bin")
    bad = bytearray(data)
    bad[8:12] = struct.pack("<i", 10**6)  # first run claims more zeros than pixels
    (tmp_path / "bad.bin").write_bytes(bytes(bad))
    with pytest.raises(RecordingError, match=r"bad\.bin: corrupt BIWI depth run"):
        read_biwi_depth(tmp_path / "bad.bin")


def test_biwi_calibration_parse(tmp_path):
    K = np.array([[575.816, 0, 320], [0, 575.816, 240], [0, 0, 1]])
    R = np.array([[0.99, 0.01, 0], [-0.01, 0.99, 0], [0, 0, 1]])
    write_biwi_cal(tmp_path / "rgb.cal", K, R, np.array([-24.5, 0.3, 1.0]), (640, 480))
    cal = read_biwi_calibration(tmp_path / "rgb.cal")
    assert (
        np.allclose(cal.intrinsics, K)
        and np.allclose(cal.rotation, R)
        and np.allclose(cal.translation, [-24.5, 0.3, 1.0])
    )
    assert cal.size == (640, 480)
    (tmp_path / "junk.cal").write_text("1 2 3\nfoo\n")
    with pytest.raises(RecordingError, match=r"junk\.cal: not a BIWI calibration"):
        read_biwi_calibration(tmp_path / "junk.cal")


def test_register_depth_shifts_a_plane_by_baseline_disparity():
    # A fronto-parallel plane at Z seen from a camera translated by T=(tx,0,0) moves by fx*tx/Z pixels.
    K = Camera(100.0, 100.0, 32.0, 24.0, 64, 48)
    depth = np.zeros((48, 64), np.uint16)
    depth[10:30, 10:40] = 1000
    out = register_depth(depth, K, K, np.eye(3), np.array([50.0, 0.0, 0.0]))
    shift = round(100.0 * 50.0 / 1000.0)  # 5 px
    assert np.array_equal(out > 0, np.roll(depth > 0, shift, axis=1))
    assert set(np.unique(out[out > 0])) == {1000}
    assert np.array_equal(register_depth(depth, K, K, np.eye(3), np.zeros(3)), depth)


def test_biwi_directory(tmp_path):
    rng = np.random.default_rng(3)
    d = tmp_path / "07"
    d.mkdir()
    depths = []
    for i in (3, 4, 10):
        rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        cv2.imwrite(str(d / f"frame_{i:05d}_rgb.png"), rgb)
        depths.append(random_depth(rng))
        write_biwi_depth(d / f"frame_{i:05d}_depth.bin", depths[-1])
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    write_biwi_cal(d / "depth.cal", K)
    write_biwi_cal(d / "rgb.cal", K)  # identity extrinsics: registration must leave depth unchanged
    rec = open_recording(d)
    assert rec.name == "07" and rec.frame_ids == ["00003", "00004", "00010"]
    assert rec.intrinsics == Camera(60.0, 60.0, 32.0, 24.0, 64, 48)
    for (_fid, rgb, depth), want in zip(rec.frames(), depths):
        assert rgb.shape == (48, 64, 3) and np.array_equal(depth, want)
    (d / "frame_00004_depth.bin").unlink()
    with pytest.raises(RecordingError, match=r"frame_00004_depth\.bin: missing depth file"):
        open_recording(d)


# ----------------------------------------------------------------------------- frame directories


def test_frame_dir_reads_frames_intrinsics_and_boxes(tmp_path):
    frames = write_frame_dir(tmp_path / "rec", n=3)
    (tmp_path / "rec" / "intrinsics.json").write_text(
        json.dumps({"fx": 1000, "fy": 900, "cx": 64, "cy": 48, "width": 128, "height": 96})
    )
    (tmp_path / "rec" / "face_boxes.json").write_text(json.dumps({"0000": [5, 6, 30, 40]}))
    rec = open_recording(tmp_path / "rec")
    assert rec.frame_ids == ["0000", "0001", "0002"] and rec.face_boxes == {"0000": (5, 6, 30, 40)}
    for (_fid, rgb, depth), (want_rgb, want_depth) in zip(rec.frames(), frames):
        assert np.array_equal(rgb, want_rgb) and np.array_equal(depth, want_depth)
    # calibrated at 128x96, images are 64x48: everything halves
    assert rec.intrinsics_for(64, 48) == Camera(500, 450, 32, 24, 64, 48)


def test_default_intrinsics_are_kinect_v1_scaled(tmp_path):
    write_frame_dir(tmp_path / "rec", n=1)
    k = open_recording(tmp_path / "rec").intrinsics_for(320, 240)
    assert (k.fx, k.fy, k.cx, k.cy) == (pytest.approx(287.9), pytest.approx(287.9), 160, 120)


def test_frame_dir_errors_name_the_file(tmp_path):
    write_frame_dir(tmp_path / "rec", n=3)
    d = tmp_path / "rec"
    (d / "0001_rgb.png").write_bytes(b"not a png")
    with pytest.raises(RecordingError, match=r"0001_rgb\.png: unreadable or corrupt image"):
        list(open_recording(d).frames())
    cv2.imwrite(str(d / "0001_rgb.png"), np.zeros((48, 64, 3), np.uint8))
    cv2.imwrite(str(d / "0002_depth.png"), np.zeros((48, 64), np.uint8))  # 8-bit depth
    with pytest.raises(RecordingError, match=r"0002_depth\.png: depth must be a single-channel 16-bit"):
        list(open_recording(d).frames())
    cv2.imwrite(str(d / "0002_depth.png"), np.zeros((48, 64), np.uint16))
    with pytest.raises(RecordingError, match=r"0002_rgb\.png: depth is all zero"):
        list(open_recording(d).frames())
    (d / "face_boxes.json").write_text('{"0000": [10, 10, 5, 20]}')
    with pytest.raises(RecordingError, match=r"face_boxes\.json \[0000\]: face box must be x0,y0,x1,y1"):
        open_recording(d)
    with pytest.raises(RecordingError, match="no recording frames"):
        open_recording(tmp_path)
    with pytest.raises(RecordingError, match="does not exist"):
        open_recording(tmp_path / "nope")


# ----------------------------------------------------------------------------- .npz


def test_npz_metres_and_millimetres_agree(tmp_path):
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 255, (2, 48, 64, 3), dtype=np.uint8)
    mm = np.stack([random_depth(rng), random_depth(rng)])
    np.savez(tmp_path / "mm.npz", rgb=rgb, depth=mm)
    metres = mm.astype(np.float64) / 1000
    metres[mm == 0] = np.nan  # float recordings often mark invalid depth as NaN
    np.savez(tmp_path / "m.npz", rgb=rgb, depth=metres, intrinsics=np.array([50.0, 51.0, 30.0, 20.0]))
    a, b = open_recording(tmp_path / "mm.npz"), open_recording(tmp_path / "m.npz")
    assert a.frame_ids == b.frame_ids == ["0000", "0001"] and a.name == "mm"
    for (_, ra, da), (_, rb, db) in zip(a.frames(), b.frames()):
        assert np.array_equal(ra, rb) and db.dtype == np.uint16 and np.array_equal(da, db)
    assert a.intrinsics is None and b.intrinsics == Camera(50.0, 51.0, 30.0, 20.0, 64, 48)


def test_npz_shape_errors(tmp_path):
    np.savez(tmp_path / "bad.npz", rgb=np.zeros((2, 4, 4, 3), np.uint8), depth=np.ones((3, 4, 4), np.uint16))
    with pytest.raises(RecordingError, match=r"bad\.npz: 2 RGB frames but 3 depth frames"):
        open_recording(tmp_path / "bad.npz")
    np.savez(tmp_path / "nodepth.npz", rgb=np.zeros((2, 4, 4, 3), np.uint8))
    with pytest.raises(RecordingError, match=r"nodepth\.npz: missing array 'depth'"):
        open_recording(tmp_path / "nodepth.npz")
    np.savez(tmp_path / "size.npz", rgb=np.zeros((1, 4, 4, 3), np.uint8), depth=np.ones((1, 4, 5), np.uint16))
    with pytest.raises(RecordingError, match=r"size\.npz\[frame 0000\]: RGB is 4x4 but depth is 5x4"):
        list(open_recording(tmp_path / "size.npz").frames())
