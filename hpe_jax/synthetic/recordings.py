"""Synthetic RGB-D recordings in the frame-directory format of ``hpe_jax.occlusion.recording``.

A recording is a person facing a Kinect-like camera in front of a textured wall: frame 0 shows the
face alone, frames 1.. show an object of one kind held in front of it (new placement every frame, the
head drifting a little). Files::

    NNNN_rgb.png             8-bit RGB
    NNNN_depth.png           16-bit depth in millimetres, 0 = invalid
    NNNN_occluder_mask.png   8-bit, 255 on the VISIBLE object (ground truth for extractor tests)
    intrinsics.json          {"fx", "fy", "cx", "cy", "width", "height"} (Kinect v1 focal length)
    face_boxes.json          {"0000": [x0, y0, x1, y1], ...} int px, x1/y1 exclusive, of the face
                             mask without the object
    recording.json           kind, seed, per-frame poses, noise settings (not read by the extractor)

``noise``: None (exact depth), ``"kinect"`` or a :class:`KinectNoise`: axial noise growing with depth,
disparity-like quantisation, zero holes (random blobs and the shadow band beside depth edges), flying
pixels along edges and a few outliers.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from hpe_jax.core.fsutil import atomic_directory
from hpe_jax.core.pose import Camera, rotation_matrix
from hpe_jax.synthetic import head as head_model
from hpe_jax.synthetic.occluders import OCCLUDER_KINDS, occluder_parts, place_in_front
from hpe_jax.synthetic.render import Scene, render

KINECT_V1_FOCAL_PX = 575.8  # at 640 px width
DEFAULT_RECORDING_SIZE = (320, 240)  # width, height


@dataclasses.dataclass(frozen=True)
class KinectNoise:
    """Kinect v1-like depth artefacts (defaults after Nguyen et al. 2012 / Khoshelham & Elberink 2012)."""

    axial_sigma_m: tuple = (0.0012, 0.0019)  # sigma(z) = a + b (z - 0.4)^2
    quant_coeff: float = 2.85e-3  # quantisation step = coeff * z^2 (m)
    hole_blobs_per_mpx: float = 80.0  # random zero blobs per megapixel
    shadow_px: int = 2  # zero band on the right of near-to-far depth edges
    flying_prob: float = 0.5  # probability an edge pixel gets an interpolated (flying) depth
    outlier_fraction: float = 0.001
    edge_m: float = 0.04  # depth jump that counts as an edge


def rng_for(*key) -> np.random.Generator:
    """A numpy Generator seeded from a sha256 of ``key`` (stable across runs and platforms)."""
    digest = hashlib.sha256(repr(key).encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:16], "little"))


def kinect_camera(width: int, height: int) -> Camera:
    f = KINECT_V1_FOCAL_PX * width / 640.0
    return Camera(f, f, width / 2.0, height / 2.0, width, height)


def apply_kinect_noise(depth_m: np.ndarray, noise: KinectNoise, rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of a depth map in metres (0 = invalid stays invalid)."""
    valid = depth_m > 0
    z = depth_m.astype(np.float64)
    sigma = noise.axial_sigma_m[0] + noise.axial_sigma_m[1] * (z - 0.4) ** 2
    z = z + rng.normal(0.0, 1.0, z.shape) * sigma
    step = noise.quant_coeff * z**2
    z = np.where(valid, np.round(z / np.maximum(step, 1e-6)) * step, 0.0)
    h, w = z.shape
    # Edges: the 3x3 max/min of the clean depth differ by more than edge_m.
    big = np.where(valid, depth_m, 10.0).astype(np.float32)
    hi = cv2.dilate(big, np.ones((3, 3), np.uint8))
    lo = cv2.erode(big, np.ones((3, 3), np.uint8))
    edge = (hi - lo) > noise.edge_m
    flying = edge & (rng.uniform(size=z.shape) < noise.flying_prob) & valid
    mix = rng.uniform(0.2, 0.8, z.shape)
    z[flying] = (lo * mix + np.minimum(hi, 10.0) * (1 - mix))[flying]
    # Shadow band: pixels just right of a near->far step see no IR pattern.
    step_right = np.zeros_like(valid)
    step_right[:, 1:] = (depth_m[:, 1:] - depth_m[:, :-1]) > noise.edge_m
    shadow = (
        cv2.dilate(
            step_right.astype(np.uint8),
            np.ones((1, 2 * noise.shadow_px + 1), np.uint8),
            anchor=(2 * noise.shadow_px, 0),
        )
        > 0
    )
    z[shadow] = 0.0
    for _ in range(rng.poisson(noise.hole_blobs_per_mpx * h * w / 1e6)):
        cx, cy, r = int(rng.integers(w)), int(rng.integers(h)), int(rng.integers(1, 4))
        cv2.circle(z, (cx, cy), r, 0.0, -1)
    out = rng.uniform(size=z.shape) < noise.outlier_fraction
    z[out] = rng.uniform(0.5, 4.0, int(out.sum()))
    return z.astype(np.float32)


def _noise_settings(noise) -> KinectNoise | None:
    if noise is None or isinstance(noise, KinectNoise):
        return noise
    if noise == "kinect":
        return KinectNoise()
    raise ValueError(f"noise must be None, 'kinect' or a KinectNoise, got {noise!r}")


def _write_png(path: Path, img: np.ndarray) -> None:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def write_synthetic_recording(
    out_dir,
    *,
    occluder_kind: str,
    num_frames: int,
    seed: int,
    size: tuple[int, int] = DEFAULT_RECORDING_SIZE,
    noise=None,
    overwrite: bool = False,
) -> Path:
    """Write one recording (frame 0 clean, frames 1..num_frames-1 occluded) to ``out_dir``; deterministic
    in (occluder_kind, num_frames, seed, size, noise). Written to a temporary sibling and renamed, so a
    failure leaves nothing half-written. ``size`` is (width, height)."""
    if occluder_kind not in OCCLUDER_KINDS:
        raise ValueError(f"unknown occluder kind {occluder_kind!r}; kinds are {OCCLUDER_KINDS}")
    if num_frames < 2:
        raise ValueError(f"a recording needs >= 2 frames (one clean, one occluded), got {num_frames}")
    noise_cfg = _noise_settings(noise)
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir} already exists (pass overwrite=True to replace it)")
    width, height = int(size[0]), int(size[1])
    cam = kinect_camera(width, height)
    rng = rng_for("recording", occluder_kind, seed)
    ident = head_model.sample_identity(rng)
    expr = head_model.sample_expression(rng)
    base_pose = np.array([rng.uniform(-30, 30), rng.uniform(-15, 15), rng.uniform(-10, 10)])
    # Head 0.55-0.75 m away: the face spans ~70-100 px at 320 px width, as in close Kinect recordings.
    head_t = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), rng.uniform(0.55, 0.75)])
    wall = float(rng.uniform(1.4, 2.5))
    scene = Scene(
        head_position=tuple(head_t),
        light_dir=(rng.uniform(-0.6, 0.6), -0.5, -1.0),
        background_seed=int(rng.integers(2**31)),
    )

    with atomic_directory(out_dir) as tmp:
        boxes, frames = {}, []
        for f in range(num_frames):
            pose = tuple(float(a) for a in base_pose + (rng.uniform(-3, 3, 3) if f else 0.0))
            R = rotation_matrix(*pose)
            objects = []
            if f > 0:
                nose_z = float((R @ head_model.head_landmarks(ident, expr)[3] + head_t)[2])
                objects = place_in_front(occluder_kind, occluder_parts(occluder_kind, rng), rng, R, head_t, nose_z)
            r = render(ident, expr, pose, scene, cam, objects=objects, background_depth=wall)
            depth = r.depth if noise_cfg is None else apply_kinect_noise(r.depth, noise_cfg, rng)
            fid = f"{f:04d}"
            _write_png(tmp / f"{fid}_rgb.png", r.image)
            _write_png(tmp / f"{fid}_depth.png", np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16))
            _write_png(tmp / f"{fid}_occluder_mask.png", r.occluder_mask.astype(np.uint8) * 255)
            boxes[fid] = [int(v) for v in r.face_box]
            frames.append({"frame": fid, "pose": list(pose), "occluder_px": int(r.occluder_mask.sum())})
        (tmp / "intrinsics.json").write_text(json.dumps(cam.as_json()))
        (tmp / "face_boxes.json").write_text(json.dumps(boxes, indent=1))
        meta = {
            "generator": "hpe_jax.synthetic.recordings",
            "kind": occluder_kind,
            "seed": seed,
            "size": [width, height],
            "wall_depth_m": wall,
            "frames": frames,
            "noise": dataclasses.asdict(noise_cfg) if noise_cfg else None,
        }
        (tmp / "recording.json").write_text(json.dumps(meta, indent=1))
    return out_dir
