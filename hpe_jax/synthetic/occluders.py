"""3-D occluding objects (the paper's recordings: an object held in front of the face).

Each kind is a few ellipsoid parts in an object frame (metres, origin at the object's centre, +y down,
-z towards the camera), with a random colour and texture. :func:`place_in_front` puts one in front of a
rendered head, nearer to the camera than the nose tip, so a depth threshold just in front of the face
(the extractor's) separates it.
"""

from __future__ import annotations

import numpy as np

from hpe_jax.core.pose import euler_rotation
from hpe_jax.synthetic.raster import Part

OCCLUDER_KINDS = ("spoon", "hand", "cup", "scarf", "sunglasses", "gripper")

_METALS = np.array([[0.75, 0.75, 0.78], [0.62, 0.60, 0.55], [0.85, 0.80, 0.62]])
_SKINS = np.array([[0.94, 0.78, 0.66], [0.76, 0.57, 0.42], [0.45, 0.30, 0.20], [0.30, 0.20, 0.14]])
_TEXTURES = ("stripes_x", "stripes_y", "checker", None)


def _colour(rng: np.random.Generator) -> tuple:
    return tuple(rng.uniform(0.05, 0.95, 3))


def _texture(rng: np.random.Generator, amp=(0.1, 0.35)) -> tuple | None:
    kind = _TEXTURES[rng.integers(len(_TEXTURES))]
    if kind is None:
        return None
    return (kind, float(rng.uniform(6.0, 30.0)), float(rng.uniform(*amp)), float(rng.uniform(0, 2 * np.pi)))


def _spoon(rng):
    col = tuple(_METALS[rng.integers(len(_METALS))] * rng.uniform(0.85, 1.1))
    s = rng.uniform(0.7, 0.9)  # 0.13-0.17 m long: fits the extractor's widened face region
    return [
        Part((0.0, -0.055 * s, 0.0), (0.022 * s, 0.032 * s, 0.006), col, 0, specular=0.7),  # bowl
        Part((0.0, 0.035 * s, 0.002), (0.0075, 0.065 * s, 0.004), col, 0, specular=0.6),  # handle
    ]


def _hand(rng):
    col = tuple(_SKINS[rng.integers(len(_SKINS))] * rng.uniform(0.9, 1.08))
    s = rng.uniform(0.9, 1.12)
    parts = [Part((0.0, 0.0, 0.0), (0.042 * s, 0.048 * s, 0.014 * s), col, 0)]
    spread = rng.uniform(0.0, 12.0)
    for i, x in enumerate((-0.027, -0.009, 0.009, 0.027)):
        length = (0.026, 0.031, 0.030, 0.024)[i] * s
        parts.append(
            Part(
                (x * s, -0.048 * s - length * 0.8, 0.0),
                (0.0085 * s, length, 0.0075 * s),
                col,
                0,
                rotation=euler_rotation(rz=(i - 1.5) * spread),
            )
        )
    parts.append(
        Part(
            (0.05 * s, -0.005 * s, -0.004), (0.009 * s, 0.027 * s, 0.009 * s), col, 0, rotation=euler_rotation(rz=-45.0)
        )
    )
    return parts


def _cup(rng):
    col = _colour(rng)
    r, h = rng.uniform(0.035, 0.045), rng.uniform(0.08, 0.11)
    body = Part(
        (0.0, 0.0, 0.0),
        (r, h, r),
        col,
        0,
        clip=(((0.0, 1.0, 0.0), 0.5), ((0.0, -1.0, 0.0), 0.5)),
        texture=_texture(rng),
        specular=0.25,
    )
    handle = Part((r + 0.006, 0.0, 0.0), (0.007, 0.024, 0.016), col, 0, specular=0.25)
    return [body, handle]


def _scarf(rng):
    if rng.uniform() < 0.5:  # striped scarf wrapped high
        return [
            Part(
                (0.0, 0.0, 0.0), (0.09, 0.045, 0.03), _colour(rng), 0, texture=_texture(rng, (0.2, 0.45)), specular=0.0
            )
        ]
    col = tuple(np.array([0.55, 0.75, 0.85]) * rng.uniform(0.8, 1.15)) if rng.uniform() < 0.6 else _colour(rng)
    return [Part((0.0, 0.0, 0.0), (0.065, 0.042, 0.02), col, 0, texture=("stripes_y", 40.0, 0.06, 0.0), specular=0.05)]


def _sunglasses(rng):
    frame = _colour(rng) if rng.uniform() < 0.4 else (0.05, 0.05, 0.05)
    lens = tuple(np.array(_colour(rng)) * 0.25)
    return [
        Part((-0.031, 0.0, 0.0), (0.023, 0.017, 0.005), lens, 0, specular=0.9),
        Part((0.031, 0.0, 0.0), (0.023, 0.017, 0.005), lens, 0, specular=0.9),
        Part((0.0, -0.006, 0.0), (0.01, 0.003, 0.003), frame, 0),
        Part((-0.056, -0.004, 0.04), (0.003, 0.003, 0.045), frame, 0),
        Part((0.056, -0.004, 0.04), (0.003, 0.003, 0.045), frame, 0),
    ]


def _gripper(rng):
    col = tuple(
        np.array([[0.55, 0.56, 0.6], [0.9, 0.45, 0.1], [0.15, 0.3, 0.7]])[rng.integers(3)] * rng.uniform(0.85, 1.1)
    )
    gap = rng.uniform(0.012, 0.03)
    dark = (0.12, 0.12, 0.13)
    return [
        # A boxy body as the union of three ellipsoids, each flattest along another axis.
        Part((0.0, 0.0, 0.0), (0.05, 0.03, 0.03), col, 0, texture=_texture(rng, (0.05, 0.15)), specular=0.3),
        Part((0.0, 0.0, 0.0), (0.042, 0.036, 0.03), col, 0, specular=0.3),
        Part((0.0, 0.0, 0.0), (0.042, 0.03, 0.036), col, 0, specular=0.3),
        Part((0.0, 0.055, 0.0), (0.02, 0.04, 0.02), col, 0, specular=0.3),  # wrist
        Part((-gap - 0.008, -0.055, 0.0), (0.008, 0.035, 0.013), dark, 0, specular=0.2),
        Part((gap + 0.008, -0.055, 0.0), (0.008, 0.035, 0.013), dark, 0, specular=0.2),
    ]


_BUILDERS = {
    "spoon": _spoon,
    "hand": _hand,
    "cup": _cup,
    "scarf": _scarf,
    "sunglasses": _sunglasses,
    "gripper": _gripper,
}
# Where on the face each kind is held (head-frame point, metres): eyes for glasses, mouth/nose for the
# scarf, the face centre otherwise.
_TARGET = {"sunglasses": (0.0, -0.004, -0.09), "scarf": (0.0, 0.045, -0.09)}


def occluder_parts(kind: str, rng: np.random.Generator) -> list[Part]:
    """Parts of one random object of ``kind`` in its object frame."""
    if kind not in _BUILDERS:
        raise ValueError(f"unknown occluder kind {kind!r}; kinds are {OCCLUDER_KINDS}")
    return _BUILDERS[kind](rng)


def place_in_front(
    kind: str, parts: list[Part], rng: np.random.Generator, head_R: np.ndarray, head_t, nose_tip_depth: float
) -> list[Part]:
    """Move ``parts`` (object frame) in front of the head: over the kind's target point, 3-12 cm nearer
    the camera than the nose tip, with a random in-plane rotation and some tilt."""
    target = head_R @ np.asarray(_TARGET.get(kind, (0.0, 0.02, -0.09))) + np.asarray(head_t)
    if kind in ("sunglasses", "scarf"):  # worn: follow the head's orientation, small jitter
        R = head_R @ euler_rotation(rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(-8, 8))
        lateral, gap = 0.01, rng.uniform(0.03, 0.05)
    else:
        R = euler_rotation(rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-70, 70))
        lateral, gap = 0.035, rng.uniform(0.03, 0.12)
    pos = target + np.array([rng.uniform(-lateral, lateral), rng.uniform(-lateral, lateral), 0.0])
    pos[2] = nose_tip_depth - gap
    return [p.transformed(R, pos) for p in parts]
