"""Write the tiny fake BIWI Kinect Head Pose release used by the builder test (no real data).

True layout and formats: ``hpdb/NN/frame_XXXXX_rgb.png`` (640x480 PNG), ``frame_XXXXX_pose.txt``
(3 rotation rows, blank line, head centre in mm), ``frame_XXXXX_depth.bin`` (int32 width, height, then
runs of int32 n_empty, int32 n_full, n_full int16 depths), ``rgb.cal`` / ``depth.cal`` (3x3 intrinsics,
blank, distortion, blank, 3x3 extrinsic rotation, blank, translation). The calibration numbers are the
ones shown for sequence 12 on the dataset's public card (Hugging Face ``biwi_kinect_head_pose``).

Rotations are built from the intended (yaw, pitch, roll) independently of the builder's reader, with
scipy: Hopenet's convention reads the transposed file matrix r as r = Rz(-roll) Ry(-yaw) Rx(pitch).

Run: ``python data_builders/biwi_kinect/dummy_data/make_dummy_data.py``.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

HERE = Path(__file__).resolve().parent
W, H = 640, 480

RGB_K = np.array([[517.679, 0, 320], [0, 517.679, 240.5], [0, 0, 1]])
RGB_R = np.array(
    [[0.999947, 0.00432361, 0.00929419], [-0.00446314, 0.999877, 0.0150443], [-0.009228, -0.015085, 0.999844]]
)
RGB_T = np.array([-24.0198, 5.8896, -13.2308])
DEPTH_K = np.array([[575.816, 0, 320], [0, 575.816, 240], [0, 0, 1]])

# (sequence, frame number, yaw, pitch, roll in degrees, head centre mm in the depth camera frame).
# 01, 05 and 15 are in TRAIN70_SEQUENCES, 02 in TEST30_SEQUENCES; 01, 02, 05 in test_01_05, 15 is not.
SAMPLES = (
    ("01", 3, 10.0, -5.0, 2.0, (43.4, -30.7, 906.9)),
    ("01", 4, 35.0, 12.0, -8.0, (60.0, -20.0, 950.0)),
    ("02", 3, -50.0, 20.0, 5.0, (-80.0, 10.0, 1000.0)),
    ("02", 7, 0.5, -40.0, 25.0, (0.0, 40.0, 850.0)),
    ("05", 12, 20.0, 8.0, -3.0, (-30.0, 0.0, 980.0)),
    ("15", 3, -70.0, 3.0, -15.0, (20.0, -50.0, 1100.0)),
)


def expected() -> list[dict]:
    return [
        {
            "id": f"{seq}/frame_{n:05d}",
            "seq": seq,
            "frame": f"frame_{n:05d}",
            "yaw": yaw,
            "pitch": pitch,
            "roll": roll,
            "centre": np.array(c),
        }
        for seq, n, yaw, pitch, roll, c in SAMPLES
    ]


def file_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """The matrix as written in pose.txt (Hopenet transposes it before reading angles)."""
    r = Rotation.from_euler("ZYX", [-roll, -yaw, pitch], degrees=True).as_matrix()
    return r.T


def _matrix_text(rows) -> str:
    return "".join(" ".join(f"{v:g}" for v in row) + " \n" for row in rows)


def cal_text(k, dist, r, t) -> str:
    return _matrix_text(k) + "\n" + _matrix_text([dist]) + "\n" + _matrix_text(r) + "\n" + _matrix_text([t])


def pose_text(rot, centre) -> str:
    return _matrix_text(rot) + "\n" + _matrix_text([centre])


def depth_bin(depth: np.ndarray) -> bytes:
    """Run-length encode an HxW int16 depth image the way the release stores it."""
    flat = depth.reshape(-1).astype(np.int16)
    out = [struct.pack("<ii", depth.shape[1], depth.shape[0])]
    p = 0
    while p < flat.size:
        e = p
        while e < flat.size and flat[e] == 0:
            e += 1
        f = e
        while f < flat.size and flat[f] != 0:
            f += 1
        out.append(struct.pack("<ii", e - p, f - e) + flat[e:f].astype("<i2").tobytes())
        p = f
    return b"".join(out)


def project_rgb(centre) -> tuple[float, float, float]:
    x = RGB_R @ centre + RGB_T
    return RGB_K[0, 0] * x[0] / x[2] + RGB_K[0, 2], RGB_K[1, 1] * x[1] / x[2] + RGB_K[1, 2], x[2]


def frame_image(s: dict, i: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[:] = (40, 60 + 20 * i, 90)  # flat background keeps the PNG a few KB
    u, v, z = project_rgb(s["centre"])
    r = int(517.679 * 80 / z)
    cv2.ellipse(img, (int(u), int(v)), (int(r * 0.75), r), 0, 0, 360, (205, 165, 145), -1)
    return img


def frame_depth(s: dict) -> np.ndarray:
    d = np.zeros((H, W), np.int16)
    u = int(DEPTH_K[0, 0] * s["centre"][0] / s["centre"][2] + DEPTH_K[0, 2])
    v = int(DEPTH_K[1, 1] * s["centre"][1] / s["centre"][2] + DEPTH_K[1, 2])
    cv2.circle(d, (u, v), 20, int(s["centre"][2]), -1)
    return d


def write(root: Path = HERE) -> None:
    base = root / "hpdb"
    for i, s in enumerate(expected()):
        seq_dir = base / s["seq"]
        seq_dir.mkdir(parents=True, exist_ok=True)
        (seq_dir / "rgb.cal").write_text(cal_text(RGB_K, [0, 0, 0, 0], RGB_R, RGB_T))
        (seq_dir / "depth.cal").write_text(cal_text(DEPTH_K, [0, 0, 0, 0], np.eye(3), [0, 0, 0]))
        (seq_dir / f"{s['frame']}_pose.txt").write_text(
            pose_text(file_rotation(s["yaw"], s["pitch"], s["roll"]), s["centre"])
        )
        (seq_dir / f"{s['frame']}_depth.bin").write_bytes(depth_bin(frame_depth(s)))
        cv2.imwrite(str(seq_dir / f"{s['frame']}_rgb.png"), cv2.cvtColor(frame_image(s, i), cv2.COLOR_RGB2BGR))


if __name__ == "__main__":
    write()
