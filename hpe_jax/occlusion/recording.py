"""RGB-D recordings for occluder extraction: one :class:`Recording` over three on-disk formats.

Formats (:func:`open_recording` tells them apart):

(a) **frame directory** -- ``NNNN_rgb.png`` + ``NNNN_depth.png`` (16-bit PNG, millimetres, 0 = invalid),
    optional ``intrinsics.json`` ``{"fx", "fy", "cx", "cy", "width", "height"}`` (scaled when the images
    have another size) and optional ``face_boxes.json`` ``{"0000": [x0, y0, x1, y1], ...}``.
(b) **.npz file** -- ``rgb`` [T,H,W,3] uint8, ``depth`` [T,H,W] and optional ``intrinsics`` [fx,fy,cx,cy].
    The depth unit is told by dtype: integer dtypes are millimetres, floating dtypes are metres
    (converted to mm; NaN/inf/<=0 become 0 = invalid). Frame ids are ``0000``, ``0001``, ...
(c) **BIWI Kinect** -- ``frame_XXXXX_rgb.png`` + ``frame_XXXXX_depth.bin`` (BIWI's run-length depth),
    with ``depth.cal`` / ``rgb.cal`` when present, read by :mod:`hpe_jax.data.biwi` (the one BIWI reader).
    BIWI depth is not
    registered to the RGB camera: with ``rgb.cal`` present the depth is re-projected into the RGB image
    (:func:`register_depth`), taking ``rgb.cal``'s rotation R / translation T (mm) as the RGB camera's
    pose relative to the depth camera (``X_rgb = R @ X_depth + T``), as the BIWI readme describes.

Without calibration the intrinsics default to the Kinect v1's: fx = fy = 575.8 px at 640 px width
(scaled with the image width), principal point at the image centre.

Frames are read lazily (a BIWI run has ~1000 frames); every read is validated and raises
:class:`RecordingError` naming the offending file.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from hpe_jax.core.fsutil import read_json
from hpe_jax.core.pose import Camera
from hpe_jax.data import biwi
from hpe_jax.data.errors import DataError

KINECT_V1_FOCAL_PX = 575.8  # at 640x480 (BIWI depth.cal: 575.816)
KINECT_V1_WIDTH = 640

Box = tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive end), pixels


class RecordingError(ValueError):
    """A recording that is missing files, inconsistent or unreadable."""


def kinect_v1_camera(width: int, height: int) -> Camera:
    """A Kinect v1's RGB camera for images of ``width`` x ``height`` (when a recording gives none)."""
    f = KINECT_V1_FOCAL_PX * width / KINECT_V1_WIDTH
    return Camera(f, f, width / 2.0, height / 2.0, width, height)


@dataclasses.dataclass
class Recording:
    """An RGB-D recording: ``frames()`` yields ``(frame_id, rgb uint8 HxWx3 RGB, depth_mm uint16 HxW)``.

    ``frame_ids`` are in recording order; the first is the occluder-free reference frame.
    """

    source: Path
    name: str
    frame_ids: list[str]
    intrinsics: Camera | None  # None: not known until the first frame gives the image size
    face_boxes: dict[str, Box]
    _load: Callable[[str], tuple[np.ndarray, np.ndarray]]
    _describe: Callable[[str], str]

    def __len__(self) -> int:
        return len(self.frame_ids)

    def describe(self, frame_id: str) -> str:
        """Where a frame's RGB lives (for error messages)."""
        return self._describe(frame_id)

    def read_frame(self, frame_id: str) -> tuple[np.ndarray, np.ndarray]:
        rgb, depth = self._load(frame_id)
        if rgb.shape[:2] != depth.shape:
            raise RecordingError(
                f"{self.describe(frame_id)}: RGB is {rgb.shape[1]}x{rgb.shape[0]} but depth is "
                f"{depth.shape[1]}x{depth.shape[0]} (RGB and depth must be registered, same size)"
            )
        if not depth.any():
            raise RecordingError(f"{self.describe(frame_id)}: depth is all zero (no valid depth pixel)")
        return rgb, depth

    def frames(self) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
        for fid in self.frame_ids:
            rgb, depth = self.read_frame(fid)
            yield fid, rgb, depth

    def intrinsics_for(self, width: int, height: int) -> Camera:
        """Camera for this recording's image size (Kinect v1 defaults when none were given)."""
        if self.intrinsics is None:
            return kinect_v1_camera(width, height)
        if (self.intrinsics.width, self.intrinsics.height) != (width, height):
            return self.intrinsics.scaled_to(width, height)
        return self.intrinsics


# ----------------------------------------------------------------------------- image files


def read_rgb_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise RecordingError(f"{path}: unreadable or corrupt image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RecordingError(f"{path}: unreadable or corrupt depth image")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise RecordingError(f"{path}: depth must be a single-channel 16-bit PNG in mm, got {img.dtype} {img.shape}")
    return img


# ----------------------------------------------------------------------------- BIWI depth.bin / .cal


def read_biwi_depth(path) -> np.ndarray:
    """A BIWI Kinect ``*_depth.bin`` file as uint16 HxW millimetres (0 = invalid), read by
    :func:`hpe_jax.data.biwi.read_depth_bin` (the one BIWI reader)."""
    path = Path(path)
    try:
        return biwi.read_depth_bin(path.read_bytes(), str(path))
    except (OSError, DataError) as e:
        raise RecordingError(str(e)) from e


def read_biwi_calibration(path) -> biwi.Calibration:
    """A BIWI ``depth.cal`` / ``rgb.cal``, read by :func:`hpe_jax.data.biwi.parse_calibration`."""
    path = Path(path)
    try:
        return biwi.parse_calibration(path.read_text(), str(path))
    except (OSError, UnicodeDecodeError, DataError) as e:
        raise RecordingError(f"{path}: not a BIWI calibration file ({e})") from e


def _intrinsics_of(cal: biwi.Calibration, where: Path) -> Camera:
    if cal.size is None:
        raise RecordingError(f"{where}: no 'width height' line, so the image size of its intrinsics is unknown")
    k = cal.intrinsics
    return Camera(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), *cal.size)


def register_depth(depth_mm: np.ndarray, depth_K: Camera, rgb_K: Camera, R: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Re-project a depth image into the RGB camera (``X_rgb = R @ X_depth + T``, mm); nearest point wins."""
    v, u = np.nonzero(depth_mm)
    pts = depth_K.backproject(u.astype(np.float64), v.astype(np.float64), depth_mm[v, u]) @ R.T + T
    z = pts[:, 2]
    front = z > 0
    pts, z = pts[front], z[front]
    ur = np.round(pts[:, 0] * rgb_K.fx / z + rgb_K.cx).astype(np.int64)
    vr = np.round(pts[:, 1] * rgb_K.fy / z + rgb_K.cy).astype(np.int64)
    inside = (ur >= 0) & (ur < rgb_K.width) & (vr >= 0) & (vr < rgb_K.height)
    ur, vr, zi = ur[inside], vr[inside], np.clip(np.round(z[inside]), 1, 65535).astype(np.uint16)
    out = np.zeros((rgb_K.height, rgb_K.width), np.uint16)
    order = np.argsort(-zi.astype(np.int64), kind="stable")  # far first, so nearer points overwrite
    out[vr[order], ur[order]] = zi[order]
    return out


# ----------------------------------------------------------------------------- openers


def _read_intrinsics_json(path: Path) -> Camera:
    d = read_json(path, RecordingError)
    try:
        return Camera(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))
    except (KeyError, TypeError, ValueError) as e:
        raise RecordingError(f"{path}: intrinsics need numeric fx, fy, cx, cy, width, height ({e!r})") from e


def parse_box(value, where: str) -> Box:
    """``[x0, y0, x1, y1]`` (list or "x0,y0,x1,y1") -> int tuple; x1 > x0 and y1 > y0."""
    try:
        if isinstance(value, str):
            value = value.split(",")
        box = tuple(int(round(float(v))) for v in value)
    except (TypeError, ValueError) as e:
        raise RecordingError(f"{where}: face box must be 4 numbers x0,y0,x1,y1, got {value!r}") from e
    if len(box) != 4 or box[2] <= box[0] or box[3] <= box[1]:
        raise RecordingError(f"{where}: face box must be x0,y0,x1,y1 with x1>x0 and y1>y0, got {value!r}")
    return box  # type: ignore[return-value]


def _read_face_boxes(path: Path) -> dict[str, Box]:
    if not path.is_file():
        return {}
    d = read_json(path, RecordingError)
    if not isinstance(d, dict):
        raise RecordingError(f"{path}: expected an object {{frame_id: [x0, y0, x1, y1]}}")
    return {str(k): parse_box(v, f"{path} [{k}]") for k, v in d.items()}


_FRAME_RGB = re.compile(r"^(\d+)_rgb\.png$")
_BIWI_RGB = re.compile(r"^frame_(\d+)_rgb\.png$")


def _open_frame_dir(d: Path) -> Recording:
    ids = sorted((m.group(1) for p in d.iterdir() if (m := _FRAME_RGB.match(p.name))), key=int)
    for fid in ids:
        if not (d / f"{fid}_depth.png").is_file():
            raise RecordingError(f"{d / f'{fid}_depth.png'}: missing depth file for RGB frame {d / f'{fid}_rgb.png'}")
    intr = _read_intrinsics_json(d / "intrinsics.json") if (d / "intrinsics.json").is_file() else None

    def load(fid: str):
        return read_rgb_png(d / f"{fid}_rgb.png"), read_depth_png(d / f"{fid}_depth.png")

    return Recording(
        d, d.name, ids, intr, _read_face_boxes(d / "face_boxes.json"), load, lambda f: str(d / f"{f}_rgb.png")
    )


def _open_biwi_dir(d: Path, register: bool = True) -> Recording:
    ids = sorted((m.group(1) for p in d.iterdir() if (m := _BIWI_RGB.match(p.name))), key=int)
    for fid in ids:
        if not (d / f"frame_{fid}_depth.bin").is_file():
            raise RecordingError(
                f"{d / f'frame_{fid}_depth.bin'}: missing depth file for RGB frame {d / f'frame_{fid}_rgb.png'}"
            )
    depth_cal = read_biwi_calibration(d / "depth.cal") if (d / "depth.cal").is_file() else None
    rgb_cal = read_biwi_calibration(d / "rgb.cal") if (d / "rgb.cal").is_file() else None
    intr = None
    transform = None
    if rgb_cal is not None:
        intr = _intrinsics_of(rgb_cal, d / "rgb.cal")
        if register:
            depth_K = (
                _intrinsics_of(depth_cal, d / "depth.cal")
                if depth_cal is not None
                else kinect_v1_camera(intr.width, intr.height)
            )
            transform = (depth_K, intr, rgb_cal.rotation, rgb_cal.translation)
    elif depth_cal is not None:
        intr = _intrinsics_of(depth_cal, d / "depth.cal")

    def load(fid: str):
        rgb = read_rgb_png(d / f"frame_{fid}_rgb.png")
        depth = read_biwi_depth(d / f"frame_{fid}_depth.bin")
        if transform is not None and depth.shape == (transform[0].height, transform[0].width):
            depth = register_depth(depth, *transform)
        return rgb, depth

    return Recording(
        d, d.name, ids, intr, _read_face_boxes(d / "face_boxes.json"), load, lambda f: str(d / f"frame_{f}_rgb.png")
    )


def _depth_to_mm(depth: np.ndarray, path: Path) -> np.ndarray:
    if np.issubdtype(depth.dtype, np.floating):
        mm = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0) * 1000.0  # metres -> mm
        return np.clip(np.round(mm), 0, 65535).astype(np.uint16)
    if np.issubdtype(depth.dtype, np.integer):
        return np.clip(depth, 0, 65535).astype(np.uint16)
    raise RecordingError(f"{path}: depth dtype {depth.dtype} is neither integer (mm) nor float (m)")


def _open_npz(path: Path) -> Recording:
    try:
        npz = np.load(path, allow_pickle=False)
        arrays = {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as e:
        raise RecordingError(f"{path}: unreadable .npz ({e})") from e
    for key in ("rgb", "depth"):
        if key not in arrays:
            raise RecordingError(f"{path}: missing array {key!r} (has {sorted(arrays)})")
    rgb, depth = arrays["rgb"], arrays["depth"]
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise RecordingError(f"{path}: 'rgb' must be [T,H,W,3] uint8, got {rgb.shape} {rgb.dtype}")
    if depth.ndim != 3:
        raise RecordingError(f"{path}: 'depth' must be [T,H,W], got {depth.shape}")
    if len(rgb) != len(depth):
        raise RecordingError(f"{path}: {len(rgb)} RGB frames but {len(depth)} depth frames")
    depth_mm = _depth_to_mm(depth, path)
    intr = None
    if "intrinsics" in arrays:
        k = np.asarray(arrays["intrinsics"], np.float64).reshape(-1)
        if k.size != 4:
            raise RecordingError(f"{path}: 'intrinsics' must be [fx, fy, cx, cy], got {k.size} values")
        intr = Camera(*(float(x) for x in k), depth.shape[2], depth.shape[1])
    ids = [f"{i:04d}" for i in range(len(rgb))]
    face_boxes = {}
    if "face_boxes" in arrays:  # optional [T?,4] or [4] (frame 0)
        fb = np.asarray(arrays["face_boxes"]).reshape(-1, 4)
        face_boxes = {ids[i]: parse_box(b, f"{path} face_boxes[{i}]") for i, b in enumerate(fb)}
    name = path.stem

    def load(fid: str):
        i = int(fid)
        return rgb[i], depth_mm[i]

    return Recording(path, name, ids, intr, face_boxes, load, lambda f: f"{path}[frame {f}]")


def open_recording(path, *, register_biwi_depth: bool = True) -> Recording:
    """Open a recording directory (format a or c) or ``.npz`` file (format b); see the module doc."""
    path = Path(path)
    if path.is_file() and path.suffix == ".npz":
        rec = _open_npz(path)
    elif path.is_dir():
        names = [p.name for p in path.iterdir()]
        if any(_BIWI_RGB.match(n) for n in names):
            rec = _open_biwi_dir(path, register_biwi_depth)
        elif any(_FRAME_RGB.match(n) for n in names):
            rec = _open_frame_dir(path)
        else:
            raise RecordingError(f"{path}: no recording frames (expected NNNN_rgb.png or frame_XXXXX_rgb.png files)")
    elif not path.exists():
        raise RecordingError(f"{path}: recording does not exist")
    else:
        raise RecordingError(f"{path}: not a recording directory or .npz file")
    if not rec.frame_ids:
        raise RecordingError(f"{path}: recording has no frames")
    return rec
