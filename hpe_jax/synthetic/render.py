"""Render one synthetic head (optionally with occluding objects) into RGB, depth, masks and labels.

Frame size: the dataset renders square ``DEFAULT_SIZE`` = 96 px frames with the camera of
:func:`dataset_camera` (fx = fy = 2.1 x size, principal point at the centre); the head sits at ~0.8 m,
so the face box (bounding box of the face mask) is ~0.33-0.45 of the frame side: a pipeline that
loosens it by ~1.5-2x and resizes to 64 px keeps the whole loosened crop inside the frame.

Depth: metres along the camera z axis (nearer = smaller); pixels that show no surface (the background
when no wall is given) are 0. With ``background_depth`` (RGB-D recordings) the textured background is
a fronto-parallel wall at that depth.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from hpe_jax.core.pose import Camera, rotation_matrix
from hpe_jax.synthetic import head as head_model
from hpe_jax.synthetic.raster import Buffers, Part, draw, shade

DEFAULT_SIZE = 96
OCCLUDER_LABEL = 100  # label buffer value of occluding objects (all kinds)


def dataset_camera(size: int = DEFAULT_SIZE) -> Camera:
    f = 2.1 * size
    return Camera(f, f, size / 2.0, size / 2.0, size, size)


@dataclasses.dataclass(frozen=True)
class Scene:
    """Per-image conditions: head placement (metres, camera frame), lighting, background, camera noise."""

    head_position: tuple = (0.0, 0.0, 0.8)
    light_dir: tuple = (0.3, -0.4, -1.0)  # from the scene towards the light
    ambient: float = 0.45
    diffuse: float = 0.6
    background_seed: int = 0
    blur_sigma: float = 0.0
    noise_sigma: float = 0.0  # in 0..255 units
    noise_seed: int = 0

    def mirrored(self) -> Scene:
        """The scene seen in a mirror (x -> -x); background and noise are not mirrored."""
        x, y, z = self.head_position
        lx, ly, lz = self.light_dir
        return dataclasses.replace(self, head_position=(-x, y, z), light_dir=(-lx, ly, lz))


def sample_scene(rng: np.random.Generator, size: int = DEFAULT_SIZE) -> Scene:
    z = rng.uniform(0.72, 0.9)
    # Jitter of the head centre: about +-7 % of the frame in x and y.
    half_span = 0.07 * size * z / (2.1 * size)
    light = (rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 0.4), -rng.uniform(0.4, 1.2))
    return Scene(
        head_position=(rng.uniform(-half_span, half_span), rng.uniform(-half_span, half_span), z),
        light_dir=light,
        ambient=rng.uniform(0.3, 0.6),
        diffuse=rng.uniform(0.4, 0.8),
        background_seed=int(rng.integers(2**31)),
        blur_sigma=float(rng.uniform(0.0, 0.8)),
        noise_sigma=float(rng.uniform(0.0, 4.0)),
        noise_seed=int(rng.integers(2**31)),
    )


@dataclasses.dataclass
class Rendering:
    image: np.ndarray  # HxWx3 uint8 RGB
    depth: np.ndarray  # HxW float32 metres, 0 = no surface
    face_mask: np.ndarray  # HxW bool: FACE_LABELS pixels (not hair/ears/neck/scalp), occluders excluded
    head_mask: np.ndarray  # HxW bool: any head part, occluders excluded
    occluder_mask: np.ndarray  # HxW bool: occluding objects
    label: np.ndarray  # HxW int16 semantic label (-1 background, OCCLUDER_LABEL objects)
    face_box: np.ndarray  # float32 (x0, y0, x1, y1), x1/y1 exclusive, of the UNOCCLUDED face mask
    landmarks: np.ndarray  # n x 2 float32 (x, y) px of head.LANDMARK_NAMES (projected, also when hidden)
    pose: tuple  # (yaw, pitch, roll) degrees


def background_texture(seed: int, h: int, w: int) -> np.ndarray:
    """Textured (not flat) background: blurred colour noise, plus stripes or blobs, float RGB 0..1."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.05, 0.95, 3)
    coarse = rng.uniform(-0.35, 0.35, (int(rng.integers(2, 6)), int(rng.integers(2, 6)), 3)).astype(np.float32)
    img = base.astype(np.float32) + cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    kind = rng.integers(3)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if kind == 0:  # stripes at a random angle
        a = rng.uniform(0, np.pi)
        period = rng.uniform(4.0, 20.0) * h / 96
        s = np.sin((xx * np.cos(a) + yy * np.sin(a)) * 2 * np.pi / period)
        img += (rng.uniform(0.05, 0.25) * s)[..., None] * rng.uniform(-1, 1, 3).astype(np.float32)
    elif kind == 1:  # random blobs
        for _ in range(int(rng.integers(3, 9))):
            cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.05, 0.3) * h
            m = ((xx - cx) ** 2 + (yy - cy) ** 2) < r * r
            img[m] = img[m] * 0.4 + 0.6 * rng.uniform(0, 1, 3)
    fine = rng.normal(0, rng.uniform(0.01, 0.06), (h, w, 1)).astype(np.float32)
    return np.clip(img + fine, 0.0, 1.0)


def render(
    ident: head_model.Identity,
    expr: head_model.Expression,
    pose,
    scene: Scene,
    camera: Camera | None = None,
    *,
    objects: list[Part] = (),
    background_depth: float | None = None,
) -> Rendering:
    """Render the head at ``pose`` (yaw, pitch, roll degrees) and optional ``objects`` (camera frame)."""
    cam = camera or dataset_camera()
    R = rotation_matrix(*pose)
    t = np.asarray(scene.head_position, np.float64)
    buf = Buffers.empty(cam.height, cam.width)
    draw(buf, head_model.head_parts(ident, expr), cam, R, t, ident.scale)
    face_unoccluded = np.isin(buf.label, head_model.FACE_LABELS)
    if objects:
        draw(buf, [dataclasses.replace(o, label=OCCLUDER_LABEL) for o in objects], cam)
    drawn = buf.label >= 0
    rgb = shade(buf, scene.light_dir, scene.ambient, scene.diffuse)
    bg = background_texture(scene.background_seed, cam.height, cam.width)
    rgb = np.where(drawn[..., None], rgb, bg)
    if scene.blur_sigma > 0.05:
        rgb = cv2.GaussianBlur(rgb, (0, 0), scene.blur_sigma)
    img = rgb * 255.0
    if scene.noise_sigma > 0:
        img += np.random.default_rng(scene.noise_seed).normal(0.0, scene.noise_sigma, img.shape).astype(np.float32)
    image = np.clip(img + 0.5, 0, 255).astype(np.uint8)

    depth = np.where(drawn, buf.depth, 0.0).astype(np.float32)
    if background_depth is not None:
        depth[~drawn] = background_depth
    occ = buf.label == OCCLUDER_LABEL
    head = drawn & ~occ
    lm3 = head_model.head_landmarks(ident, expr) @ R.T + t
    return Rendering(
        image=image,
        depth=depth,
        face_mask=np.isin(buf.label, head_model.FACE_LABELS),
        head_mask=head,
        occluder_mask=occ,
        label=buf.label,
        face_box=mask_box(face_unoccluded),
        landmarks=cam.project(lm3).astype(np.float32),
        pose=tuple(float(a) for a in pose),
    )


def mask_box(mask: np.ndarray) -> np.ndarray:
    """(x0, y0, x1, y1) float32 bounding box of a boolean mask, x1/y1 exclusive."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise ValueError("empty mask has no bounding box (face out of frame?)")
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float32)
