"""Write the tiny fake 300W-LP release used by the builder test (no real data).

True layout and format: ``300W_LP/<subset>/<name>.jpg`` + ``<name>.mat`` for AFW, HELEN, IBUG, LFPW,
a ``*_Flip`` mirror folder and ``landmarks/<subset>/<name>_pts.mat`` (both present in the release and
NOT read by the builder). The .mat files carry the release's fields: ``Pose_Para`` 1x7 (pitch, yaw,
roll in radians, tx, ty, tz, scale), ``pt2d`` 2x68, ``roi`` 1x4 and the 3DMM parameter arrays.

Run: ``python data_builders/the300w_lp_occluded/dummy_data/make_dummy_data.py``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import scipy.io

HERE = Path(__file__).resolve().parent
SIZE = 120  # the release is 450x450

# (subset, image stem, yaw, pitch, roll) in degrees.
SAMPLES = (
    ("AFW", "AFW_134212_1_0", 12.0, -8.5, 3.0),
    ("AFW", "AFW_134212_1_3", 40.0, -7.0, 4.0),
    ("HELEN", "HELEN_232194_1_0", -25.0, 10.0, -6.0),
    ("IBUG", "IBUG_image_003_1_0", 60.0, 15.0, 9.0),
    ("LFPW", "LFPW_image_test_0001_0", -80.0, -20.0, 12.5),
)
FLIPPED = ("AFW_Flip", "AFW_134212_1_0")  # a mirror image the builder must skip


def landmarks_for(i: int) -> np.ndarray:
    """68 x 2 points (x, y); sample 1 has points slightly outside the image (negative x), as rotated
    300W-LP faces do."""
    rng = np.random.default_rng(200 + i)
    pts = np.stack([rng.uniform(30, 90, 68), rng.uniform(25, 100, 68)], axis=1)
    if i == 1:
        pts[:3, 0] = [-4.0, -1.5, 2.0]
    return pts


def image_for(i: int) -> np.ndarray:
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    img = np.stack([(3 * x) % 256, (y + 40 * i) % 256, np.full_like(x, 120)], axis=-1).astype(np.uint8)
    cv2.circle(img, (60, 62), 32, (210, 170, 150), -1)
    return img


def expected() -> list[dict]:
    return [
        {
            "id": f"{subset}/{stem}",
            "subset": subset,
            "stem": stem,
            "yaw": yaw,
            "pitch": pitch,
            "roll": roll,
            "landmarks": landmarks_for(i),
        }
        for i, (subset, stem, yaw, pitch, roll) in enumerate(SAMPLES)
    ]


def _mat(s: dict) -> dict:
    return {
        "pt2d": s["landmarks"].T.copy(),
        "Pose_Para": np.array(
            [[np.radians(s["pitch"]), np.radians(s["yaw"]), np.radians(s["roll"]), 60.0, 60.0, -70.0, 0.0013]]
        ),
        "roi": np.array([[20.0, 20.0, 100.0, 100.0]]),
        "Shape_Para": np.zeros((199, 1)),
        "Exp_Para": np.zeros((29, 1)),
        "Tex_Para": np.zeros((199, 1)),
        "Color_Para": np.zeros((1, 7)),
        "Illum_Para": np.zeros((1, 10)),
    }


def write(root: Path = HERE) -> None:
    base = root / "300W_LP"
    for i, s in enumerate(expected()):
        folder = base / s["subset"]
        folder.mkdir(parents=True, exist_ok=True)
        scipy.io.savemat(folder / f"{s['stem']}.mat", _mat(s))
        cv2.imwrite(
            str(folder / f"{s['stem']}.jpg"),
            cv2.cvtColor(image_for(i), cv2.COLOR_RGB2BGR),
            [cv2.IMWRITE_JPEG_QUALITY, 90],
        )
        lm_dir = base / "landmarks" / s["subset"]
        lm_dir.mkdir(parents=True, exist_ok=True)
        scipy.io.savemat(lm_dir / f"{s['stem']}_pts.mat", {"pts_2d": s["landmarks"], "pts_3d": s["landmarks"]})
    flip_dir = base / FLIPPED[0]
    flip_dir.mkdir(parents=True, exist_ok=True)
    s = expected()[0]
    mirrored = dict(
        s,
        yaw=-s["yaw"],
        roll=-s["roll"],
        landmarks=np.stack([SIZE - 1 - s["landmarks"][:, 0], s["landmarks"][:, 1]], axis=1),
    )
    scipy.io.savemat(flip_dir / f"{FLIPPED[1]}.mat", _mat(mirrored))
    cv2.imwrite(str(flip_dir / f"{FLIPPED[1]}.jpg"), cv2.cvtColor(image_for(0)[:, ::-1], cv2.COLOR_RGB2BGR))


if __name__ == "__main__":
    write()
