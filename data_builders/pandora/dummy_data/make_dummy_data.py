"""Write the tiny fake Pandora data (in the builder's generic layout) used by the builder test.

``pandora/labels.csv`` (``id,file,yaw,pitch,roll,x0,y0,x1,y1``) and the PNG / JPEG frames it names.
No real data. Run: ``python data_builders/pandora/dummy_data/make_dummy_data.py``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
W, H = 160, 120

# (id, file, yaw, pitch, roll, box)
SAMPLES = (
    ("01/base_1_ID01/000010", "frames/01/base_1_ID01/000010_RGB.png", 5.0, -3.0, 1.0, (50.0, 20.0, 110.0, 90.0)),
    ("01/base_1_ID01/000011", "frames/01/base_1_ID01/000011_RGB.png", 25.5, 4.0, -2.0, (52.0, 22.0, 112.0, 92.0)),
    (
        "02/sunglasses_ID02/000003",
        "frames/02/sunglasses_ID02/000003_RGB.jpg",
        -60.0,
        10.0,
        8.0,
        (30.0, 15.0, 90.0, 85.0),
    ),
)


def expected() -> list[dict]:
    return [{"id": i, "file": f, "yaw": y, "pitch": p, "roll": r, "box": np.array(b)} for i, f, y, p, r, b in SAMPLES]


def write(root: Path = HERE) -> None:
    base = root / "pandora"
    base.mkdir(parents=True, exist_ok=True)
    with open(base / "labels.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "file", "yaw", "pitch", "roll", "x0", "y0", "x1", "y1"])
        for k, s in enumerate(expected()):
            w.writerow([s["id"], s["file"], s["yaw"], s["pitch"], s["roll"], *s["box"].tolist()])
            img = np.zeros((H, W, 3), np.uint8)
            img[:] = (50, 70 + 30 * k, 100)
            x0, y0, x1, y1 = s["box"].astype(int)
            cv2.ellipse(
                img, ((x0 + x1) // 2, (y0 + y1) // 2), ((x1 - x0) // 2, (y1 - y0) // 2), 0, 0, 360, (200, 160, 140), -1
            )
            path = base / s["file"]
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


if __name__ == "__main__":
    write()
