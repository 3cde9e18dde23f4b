"""Head pose and the pinhole camera: the one home of the rotation convention (evaluation's geodesic error,
the synthetic renderer) and of the camera (the renderer, the RGB-D recordings occluders are cut from).

Camera frame (OpenCV's): x to the image right, y to the image bottom, z away from the camera. A
frontal head looks down -z (its nose points at the camera); head-frame axes coincide with the camera's
at pose (0, 0, 0), so head +x is the subject's LEFT (image right when frontal).

Pose convention = AFLW2000-3D / 300W-LP ``Pose_Para`` (established on the real sample's ``pt3d_68``
in tests/test_pose_convention.py, which also shows every other order/sign is far worse):

    R(yaw, pitch, roll) = Rx(-pitch) @ Ry(yaw) @ Rz(roll)        (camera frame above, degrees)

so that, seen in the image,
- positive yaw moves the nose tip to the image LEFT of the eyes' midpoint,
- positive pitch moves the nose tip UP towards the eye line (head raised),
- positive roll turns the face clockwise: the image-right eye sits lower than the image-left one.
A horizontal image flip maps (yaw, pitch, roll) to (-yaw, pitch, -roll).
"""

from __future__ import annotations

import dataclasses

import numpy as np


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_matrix(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Head-to-camera rotation for a (yaw, pitch, roll) pose in degrees (``Pose_Para`` convention)."""
    y, p, r = np.radians([yaw, pitch, roll])
    return rot_x(-p) @ rot_y(y) @ rot_z(r)


def euler_rotation(rx: float = 0.0, ry: float = 0.0, rz: float = 0.0) -> np.ndarray:
    """Plain Rx @ Ry @ Rz in degrees, for orienting parts and objects (not a head pose)."""
    return rot_x(np.radians(rx)) @ rot_y(np.radians(ry)) @ rot_z(np.radians(rz))


@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole camera (pixels) of images ``width`` x ``height``; pixel (i, j) has its centre at
    (j + 0.5, i + 0.5)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def project(self, points: np.ndarray) -> np.ndarray:
        """N x 3 camera-frame points -> N x 2 pixel coordinates (x, y)."""
        p = np.asarray(points, np.float64)
        return np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], axis=1)

    def backproject(self, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Pixel coordinates + depth -> N x 3 camera-frame points (in the depth's unit)."""
        z = np.asarray(z, np.float64)
        return np.stack([(u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z], axis=-1)

    def scaled_to(self, width: int, height: int) -> Camera:
        """The same camera for images resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        return Camera(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)

    def as_json(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}
