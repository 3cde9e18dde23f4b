"""Readers for the raw BIWI Kinect Head Pose release (``hpdb/NN/...``).

Per sequence ``NN`` (01..24): ``frame_XXXXX_rgb.png`` (640x480), ``frame_XXXXX_pose.txt``,
``frame_XXXXX_depth.bin`` (run-length compressed depth), ``rgb.cal`` and ``depth.cal``.

``pose.txt``: three rows of the head rotation matrix, a blank line, then the head centre
(x, y, z in mm, depth-camera coordinates).

Details: docs/internals.md, ``hpe_jax.data.biwi``.
"""

from __future__ import annotations

import dataclasses
import struct

import numpy as np

from hpe_jax.data.errors import DataError

FACE_BOX_MM = (150.0, 180.0)  # width, height of the derived face box, mm at the head centre's depth
MAX_DEPTH_SIDE = 1 << 14  # a larger width/height in a depth.bin header is corruption


def _rows(text: str, where: str) -> list[list[float]]:
    rows = []
    for line in text.splitlines():
        if line.strip():
            try:
                rows.append([float(v) for v in line.split()])
            except ValueError as e:
                raise DataError(f"{where}: non-numeric line {line!r}") from e
    return rows


@dataclasses.dataclass
class BiwiPose:
    rotation: np.ndarray  # 3x3, as written in pose.txt
    centre_mm: np.ndarray  # (3,) head centre in depth-camera coordinates


def parse_pose_txt(text: str, where: str = "<pose.txt>") -> BiwiPose:
    rows = _rows(text, where)
    if len(rows) != 4 or any(len(r) != 3 for r in rows):
        raise DataError(f"{where}: expected 3 rotation rows and 1 centre row of 3 numbers, got {rows}")
    a = np.asarray(rows, np.float64)
    if not np.all(np.isfinite(a)):
        raise DataError(f"{where}: non-finite values")
    return BiwiPose(rotation=a[:3], centre_mm=a[3])


def hopenet_euler(rotation_from_file) -> np.ndarray:
    """(yaw, pitch, roll) in degrees from a pose.txt rotation, as Hopenet's ``datasets.BIWI``:
    transpose, then roll = -atan2(R10, R00), yaw = -atan2(-R20, hypot(R21, R22)),
    pitch = atan2(R21, R22)."""
    r = np.asarray(rotation_from_file, np.float64).T
    roll = -np.arctan2(r[1, 0], r[0, 0])
    yaw = -np.arctan2(-r[2, 0], np.sqrt(r[2, 1] ** 2 + r[2, 2] ** 2))
    pitch = np.arctan2(r[2, 1], r[2, 2])
    return np.degrees([yaw, pitch, roll])


@dataclasses.dataclass
class Calibration:
    intrinsics: np.ndarray  # 3x3
    distortion: np.ndarray  # (k,)
    rotation: np.ndarray  # 3x3 extrinsic
    translation: np.ndarray  # (3,) extrinsic, mm
    size: tuple[int, int] | None = None  # (width, height) when the file gives it


def parse_calibration(text: str, where: str = "<cal>") -> Calibration:
    rows = _rows(text, where)
    # 3 intrinsic rows, 1 distortion row, 3 rotation rows, 1 translation row, optional "width height".
    ok = len(rows) in (8, 9) and all(len(rows[i]) == 3 for i in (0, 1, 2, 4, 5, 6, 7))
    if not ok or (len(rows) == 9 and len(rows[8]) != 2):
        raise DataError(
            f"{where}: expected 3x3 intrinsics, distortion, 3x3 rotation, translation [, width height]; got {rows}"
        )
    k = np.asarray(rows[0:3], np.float64)
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise DataError(f"{where}: focal lengths must be positive, got {k[0, 0]}, {k[1, 1]}")
    size = (int(rows[8][0]), int(rows[8][1])) if len(rows) == 9 else None
    return Calibration(
        k, np.asarray(rows[3], np.float64), np.asarray(rows[4:7], np.float64), np.asarray(rows[7], np.float64), size
    )


def project_to_rgb(point_depth_mm, rgb_cal: Calibration) -> tuple[np.ndarray, float]:
    """Pixel (u, v) in the RGB image of a depth-camera point, and its depth (mm) in the RGB camera."""
    x = rgb_cal.rotation @ np.asarray(point_depth_mm, np.float64) + rgb_cal.translation
    if x[2] <= 0:
        raise DataError(f"point {np.asarray(point_depth_mm).tolist()} is behind the RGB camera")
    k = rgb_cal.intrinsics
    u = k[0, 0] * x[0] / x[2] + k[0, 2]
    v = k[1, 1] * x[1] / x[2] + k[1, 2]
    return np.array([u, v]), float(x[2])


def face_box(centre_depth_mm, rgb_cal: Calibration, size_mm=FACE_BOX_MM) -> np.ndarray:
    """Box (x0, y0, x1, y1) in RGB pixels: ``size_mm`` (width, height) at the head centre's depth,
    centred on the projected head centre."""
    (u, v), z = project_to_rgb(centre_depth_mm, rgb_cal)
    hx = rgb_cal.intrinsics[0, 0] * size_mm[0] / 2 / z
    hy = rgb_cal.intrinsics[1, 1] * size_mm[1] / 2 / z
    return np.array([u - hx, v - hy, u + hx, v + hy], np.float64)


def read_face_box_file(path) -> dict[str, np.ndarray]:
    """``{"NN/frame_XXXXX": (x0, y0, x1, y1)}`` from a headposeplus box file (e.g. ``Biwi_Dockerface.npz``:
    ``images`` such as ``01/frame_00003_rgb.png``, ``bbox`` as x, y, w, h in pixels)."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            images, bbox = np.asarray(npz["images"]).astype(str), np.asarray(npz["bbox"], np.float64)
    except (OSError, ValueError, KeyError) as e:
        raise DataError(f"{path}: not a face-box file with 'images' and 'bbox' arrays ({e})") from e
    if bbox.ndim != 2 or bbox.shape[1] != 4 or len(bbox) != len(images):
        raise DataError(
            f"{path}: 'bbox' must be [N, 4] (x, y, w, h) for N images, got {bbox.shape} for {len(images)} images"
        )
    if not np.all(np.isfinite(bbox)) or np.any(bbox[:, 2:] <= 0):
        raise DataError(f"{path}: 'bbox' has non-finite values or non-positive sizes")
    ids = [str(name).replace("\\", "/").removesuffix("_rgb.png") for name in images]
    boxes = np.concatenate([bbox[:, :2], bbox[:, :2] + bbox[:, 2:]], axis=1)
    return dict(zip(ids, boxes))


def read_depth_bin(data: bytes, where: str = "<depth.bin>") -> np.ndarray:
    """Decode a ``frame_XXXXX_depth.bin`` (the readme's ``loadDepthImageCompressed``: int32 width,
    height, then runs of (int32 n_empty, int32 n_full, n_full x int16)) to an HxW uint16 array in mm
    (0 = no depth; negative values, which cannot be depths, also become 0)."""
    if len(data) < 8:
        raise DataError(f"{where}: truncated depth file ({len(data)} bytes)")
    w, h = struct.unpack_from("<ii", data, 0)
    if not (0 < w <= MAX_DEPTH_SIDE and 0 < h <= MAX_DEPTH_SIDE):
        raise DataError(f"{where}: implausible BIWI depth size {w}x{h}")
    n = w * h
    out = np.zeros(n, np.int16)
    p, off = 0, 8
    while p < n:
        if off + 8 > len(data):
            raise DataError(f"{where}: truncated depth file at pixel {p} of {n}")
        n_empty, n_full = struct.unpack_from("<ii", data, off)
        off += 8
        if n_empty < 0 or n_full < 0 or p + n_empty + n_full > n:
            raise DataError(f"{where}: corrupt BIWI depth run (empty={n_empty}, full={n_full}) at pixel {p}")
        if off + 2 * n_full > len(data):
            raise DataError(f"{where}: truncated depth file at pixel {p} of {n}")
        p += n_empty
        out[p : p + n_full] = np.frombuffer(data, "<i2", n_full, off)
        off += 2 * n_full
        p += n_full
    return np.where(out > 0, out, 0).astype(np.uint16).reshape(h, w)
