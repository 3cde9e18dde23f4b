"""Write the tiny fake AFLW2000-3D release used by the builder test (no real data).

Files follow the release's true format, ``AFLW2000/image*.jpg`` (JPEG) + ``image*.mat`` (MATLAB 5 via
``scipy.io.savemat``; stems ``image_fakeN`` so that no committed file can pass for a real AFLW2000
``imageNNNNN``), with the real fields and shapes: ``Pose_Para`` 1x7 (pitch, yaw,
roll in radians, tx, ty, tz, scale), ``pt2d`` 2x21 (missing points: x = -1, y = image size + 2, as in
the release), ``pt3d_68`` 3x68, ``roi`` 1x4 and the 3DMM parameter arrays.

Run from anywhere: ``python data_builders/aflw2000_3d/dummy_data/make_dummy_data.py``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import scipy.io

HERE = Path(__file__).resolve().parent
SIZE = 120  # the release is 450x450; small keeps the test fast

# (stem, yaw, pitch, roll) in degrees; image_fake4 is out of the binned range (|yaw| >= 99).
SAMPLES = (
    ("image_fake1", 10.0, -5.0, 2.0),
    ("image_fake2", -45.5, 20.25, -12.0),
    ("image_fake3", 70.0, -30.0, 15.5),
    ("image_fake4", 105.0, 3.0, -1.0),
)
MISSING = {"image_fake2": (0, 1, 2), "image_fake3": (5, 6, 7, 8, 9, 10)}  # absent pt2d indices


def landmarks_for(i: int) -> np.ndarray:
    """21 x 2 points (x, y) inside the drawn face, shifted per sample; missing ones x=-1, y=SIZE+2."""
    rng = np.random.default_rng(100 + i)
    pts = np.stack([rng.uniform(35, 85, 21) + 3 * i, rng.uniform(30, 95, 21)], axis=1)
    return pts


def image_for(i: int, lm: np.ndarray) -> np.ndarray:
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    img = np.stack([(x * 2) % 256, (y * 2) % 256, np.full_like(x, 60 + 40 * i)], axis=-1).astype(np.uint8)
    cx, cy = lm[:, 0].mean(), lm[:, 1].mean()
    cv2.ellipse(img, (int(cx), int(cy)), (30, 38), 0, 0, 360, (200, 160, 140), -1)
    return img


def expected() -> list[dict]:
    """What the builder must produce for each sample (ids, angles, landmarks with (-1, -1) missing)."""
    out = []
    for i, (stem, yaw, pitch, roll) in enumerate(SAMPLES):
        lm = landmarks_for(i)
        present = np.ones(21, bool)
        present[list(MISSING.get(stem, ()))] = False
        out.append({"id": stem, "yaw": yaw, "pitch": pitch, "roll": roll, "landmarks": lm, "present": present})
    return out


def write(root: Path = HERE) -> None:
    folder = root / "AFLW2000"
    folder.mkdir(parents=True, exist_ok=True)
    for i, s in enumerate(expected()):
        lm = s["landmarks"]
        pt2d = lm.T.copy()
        pt2d[0, ~s["present"]] = -1.0
        pt2d[1, ~s["present"]] = SIZE + 2.0
        pose_para = np.array(
            [[np.radians(s["pitch"]), np.radians(s["yaw"]), np.radians(s["roll"]), 60.0, 60.0, -80.0, 0.0013]]
        )
        mat = {
            "pt2d": pt2d,
            "Pose_Para": pose_para,
            "pt3d_68": np.vstack([np.linspace(30, 90, 68), np.linspace(30, 95, 68), np.zeros(68)]),
            "roi": np.array([[20.0, 20.0, 100.0, 100.0]]),
            "Shape_Para": np.zeros((199, 1)),
            "Exp_Para": np.zeros((29, 1)),
            "Tex_Para": np.zeros((199, 1)),
            "Color_Para": np.zeros((1, 7)),
            "Illum_Para": np.zeros((1, 10)),
        }
        scipy.io.savemat(folder / f"{s['id']}.mat", mat)
        bgr = cv2.cvtColor(image_for(i, lm), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(folder / f"{s['id']}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])


if __name__ == "__main__":
    write()
