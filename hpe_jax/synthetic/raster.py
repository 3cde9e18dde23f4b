"""A small z-buffered ray caster for scenes made of (clipped) ellipsoids, in numpy.

Every part is an ellipsoid ``|diag(1/r) Q^T (X - c)| = 1``. A pinhole ray ``X = t d`` (d_z = 1, so t is
the depth) meets it where a quadratic in t has a root; the nearer root is the visible surface, unless a
clip plane (in the part's unit-sphere coordinates ``L``) removes it, in which case the far root is tried
(that is how the open cup and the hair cap show their inside). Each part only touches the pixels of its
projected bounding box, which keeps a whole head at a few milliseconds per 64-96 px image.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from hpe_jax.core.pose import Camera

NEAR = 0.02  # metres: surfaces nearer than this to the camera are ignored


@dataclasses.dataclass(frozen=True)
class Part:
    """One ellipsoid. ``rotation`` maps part-local axes to the parent frame (columns = axes).

    ``clip``: planes ``(n, d)`` in unit-sphere coordinates; the surface is kept where ``n . L <= d``.
    ``texture``: ``(kind, frequency, amplitude, phase)``, kinds "stripes_x", "stripes_y", "rings", "checker"
    modulate the albedo on the part's own coordinates, so textures move with the part.
    ``label``: semantic class written to the label buffer (see head.py / occluders.py).
    """

    centre: tuple
    radii: tuple
    albedo: tuple
    label: int
    rotation: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    clip: tuple = ()
    texture: tuple | None = None
    specular: float = 0.05

    def transformed(self, R: np.ndarray, t) -> Part:
        """This part moved by the rigid transform X -> R X + t."""
        c = R @ np.asarray(self.centre, np.float64) + np.asarray(t, np.float64)
        return dataclasses.replace(self, centre=tuple(c), rotation=R @ self.rotation)


@dataclasses.dataclass
class Buffers:
    """Raster output: depth in metres (inf where nothing), label (-1 where nothing), per-pixel albedo,
    unit normal (camera frame, facing the camera) and specular weight."""

    depth: np.ndarray
    label: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    specular: np.ndarray

    @classmethod
    def empty(cls, h: int, w: int) -> Buffers:
        return cls(
            depth=np.full((h, w), np.inf, np.float32),
            label=np.full((h, w), -1, np.int16),
            albedo=np.zeros((h, w, 3), np.float32),
            normal=np.zeros((h, w, 3), np.float32),
            specular=np.zeros((h, w), np.float32),
        )


_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)


def _pixel_boxes(C: np.ndarray, Q: np.ndarray, radii: np.ndarray, cam: Camera) -> np.ndarray:
    """Conservative pixel boxes (P x 4: x0, y0, x1, y1 exclusive) of parts; x1 <= x0 when off-screen."""
    corners = C[:, None, :] + np.einsum("kj,pj,pij->pki", _CORNER_SIGNS, radii, Q)  # P x 8 x 3
    z = corners[..., 2]
    zc = np.maximum(z, NEAR)
    u = cam.fx * corners[..., 0] / zc + cam.cx
    v = cam.fy * corners[..., 1] / zc + cam.cy
    boxes = np.stack([np.floor(u.min(1)), np.floor(v.min(1)), np.ceil(u.max(1)) + 1, np.ceil(v.max(1)) + 1], axis=1)
    boxes = np.clip(boxes, 0, [cam.width, cam.height, cam.width, cam.height]).astype(np.int64)
    straddle = (z <= NEAR).any(1)  # crosses the near plane: projection unbounded, scan everything
    boxes[straddle] = [0, 0, cam.width, cam.height]
    boxes[(z <= NEAR).all(1)] = 0
    return boxes


def _texture(kind: str, freq: float, amp: float, phase: float, L: np.ndarray) -> np.ndarray:
    if kind == "stripes_x":
        return 1.0 + amp * np.sin(freq * L[:, 0] + phase)
    if kind == "stripes_y":
        return 1.0 + amp * np.sin(freq * L[:, 1] + phase)
    if kind == "rings":  # strands around the part's y axis (hair)
        return 1.0 + amp * np.sin(freq * np.arctan2(L[:, 0], L[:, 2]) + phase)
    if kind == "checker":
        return 1.0 + amp * np.sign(np.sin(freq * L[:, 0] + phase) * np.sin(freq * L[:, 1] + phase))
    raise ValueError(f"unknown texture kind {kind!r}")


def _clip_ok(clip: tuple, L: np.ndarray) -> np.ndarray:
    ok = np.ones(len(L), bool)
    for n, d in clip:
        ok &= L @ np.asarray(n, np.float32) <= d
    return ok


def draw(buf: Buffers, parts, cam: Camera, R=None, t=None, scale: float = 1.0) -> None:
    """Ray-cast ``parts`` into ``buf``, keeping the nearest surface per pixel.

    The parts are moved by ``X -> scale * R X + t`` first (identity by default), which is cheaper than
    building transformed parts one by one.
    """
    if not parts:
        return
    R = np.eye(3) if R is None else np.asarray(R, np.float64)
    t = np.zeros(3) if t is None else np.asarray(t, np.float64)
    C = np.array([p.centre for p in parts], np.float64) @ (scale * R).T + t
    Q = R[None] @ np.array([p.rotation for p in parts], np.float64)
    radii = np.array([p.radii for p in parts], np.float64) * scale
    Ms = (Q / radii[:, None, :]).transpose(0, 2, 1).astype(np.float32)  # diag(1/r) Q^T per part
    Mcs = np.einsum("pij,pj->pi", Ms, C.astype(np.float32))
    boxes = _pixel_boxes(C, Q, radii, cam)
    rays = camera_rays(cam)
    depth_flat = buf.depth.reshape(-1)
    label_flat, albedo_flat = buf.label.reshape(-1), buf.albedo.reshape(-1, 3)
    normal_flat, spec_flat = buf.normal.reshape(-1, 3), buf.specular.reshape(-1)
    W = cam.width
    for part, M, Mc, (x0, y0, x1, y1) in zip(parts, Ms, Mcs, boxes):
        if x1 <= x0 or y1 <= y0:
            continue
        D = rays[y0:y1, x0:x1].reshape(-1, 3)
        Md = D @ M.T
        A = np.einsum("ij,ij->i", Md, Md)
        B = Md @ Mc
        disc = B * B - A * (Mc @ Mc - 1.0)
        idx = np.flatnonzero(disc > 0)
        if idx.size == 0:
            continue
        rows, cols = np.divmod(idx, x1 - x0)
        flat = (rows + y0) * W + (cols + x0)
        sq = np.sqrt(disc[idx])
        Ai, Bi = A[idx], B[idx]
        t_hit = (Bi - sq) / Ai
        if part.clip:
            Mdi = Md[idx]
            L = t_hit[:, None] * Mdi - Mc
            inside = np.zeros(idx.size, bool)
            ok = _clip_ok(part.clip, L)
            if not ok.all():
                far = ~ok
                t_far = (Bi[far] + sq[far]) / Ai[far]
                L_far = t_far[:, None] * Mdi[far] - Mc
                t_hit[far], L[far], inside[far] = t_far, L_far, True
                ok[far] = _clip_ok(part.clip, L_far)
            keep = ok & (t_hit > NEAR) & (t_hit < depth_flat[flat])
            if not keep.any():
                continue
            flat, t_hit, L, inside = flat[keep], t_hit[keep], L[keep], inside[keep]
        else:
            keep = (t_hit > NEAR) & (t_hit < depth_flat[flat])
            if not keep.any():
                continue
            idx, flat, t_hit = idx[keep], flat[keep], t_hit[keep]
            L = t_hit[:, None] * Md[idx] - Mc
            inside = None
        n = L @ M  # gradient direction M^T L, as rows
        n /= np.sqrt(np.einsum("ij,ij->i", n, n))[:, None] + 1e-12
        if inside is not None:
            n[inside] *= -1.0  # the inside of a shell faces the camera
        depth_flat[flat] = t_hit
        label_flat[flat] = part.label
        if part.texture is not None:
            albedo_flat[flat] = np.asarray(part.albedo, np.float32) * _texture(*part.texture, L)[:, None]
        else:
            albedo_flat[flat] = part.albedo
        normal_flat[flat] = n
        spec_flat[flat] = part.specular


def shade(buf: Buffers, light_dir, ambient: float, diffuse: float) -> np.ndarray:
    """Lambert + Blinn-Phong shading (light ``light_dir`` points from the scene TO the light); float RGB
    in [0, 1] where something was drawn, 0 elsewhere."""
    l = np.asarray(light_dir, np.float32)
    l = l / np.linalg.norm(l)
    h = l + np.array([0.0, 0.0, -1.0], np.float32)  # viewer looks down +z
    h /= np.linalg.norm(h)
    ndl = np.clip(buf.normal @ l, 0.0, None)
    ndh = np.clip(buf.normal @ h, 0.0, None)
    spec = buf.specular * ndh**24
    rgb = buf.albedo * (ambient + diffuse * ndl)[..., None] + spec[..., None]
    return np.clip(rgb, 0.0, 1.0)


_RAY_CACHE: dict[Camera, np.ndarray] = {}


def camera_rays(cam: Camera) -> np.ndarray:
    """H x W x 3 ray directions of ``cam``'s pixels with z = 1 (a ray parameter t is the depth z); cached."""
    r = _RAY_CACHE.get(cam)
    if r is None:
        u = (np.arange(cam.width, dtype=np.float32) + 0.5 - cam.cx) / cam.fx
        v = (np.arange(cam.height, dtype=np.float32) + 0.5 - cam.cy) / cam.fy
        r = np.empty((cam.height, cam.width, 3), np.float32)
        r[..., 0] = u[None, :]
        r[..., 1] = v[:, None]
        r[..., 2] = 1.0
        if len(_RAY_CACHE) > 16:
            _RAY_CACHE.clear()
        _RAY_CACHE[cam] = r
    return r
