"""Procedural 3-D heads: per-identity shape and colours, per-image expression, as ellipsoid parts.

Head frame = camera frame at pose (0, 0, 0) (see hpe_jax/core/pose.py): +x subject's left, +y down, the face
looks down -z; origin at the centre of the skull, units metres. Every identity is mirror-symmetric
except its hair parting and the expression's gaze; :meth:`Identity.mirrored` / :meth:`Expression.mirrored`
give the mirror twins, so a horizontally flipped rendering is the rendering of the mirrored head at
(-yaw, pitch, -roll).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from hpe_jax.core.pose import euler_rotation
from hpe_jax.synthetic.raster import Part

# Semantic labels of head parts (label buffer values). FACE_LABELS make the face mask: skin of the face
# and its features, not scalp, hair, ears or neck (the analogue of the landmark-bounded face region).
FACE, NOSE, EYE_WHITE, IRIS, BROW, LIPS, MOUTH, EAR, HAIR, NECK, SCALP = range(11)
FACE_LABELS = (FACE, NOSE, EYE_WHITE, IRIS, BROW, LIPS, MOUTH)
NUM_HEAD_LABELS = 11

HAIR_STYLES = ("short", "long", "bun", "side", "curly", "bald")

# 3-D landmarks, named from the SUBJECT's side like the 68-point scheme (its "right eye" is on the image
# left when frontal). Order of the (n, 2) landmark arrays the renderer returns.
LANDMARK_NAMES = ("right_eye", "left_eye", "nose_bridge", "nose_tip", "mouth_right", "mouth_left", "chin")
MIRROR_LANDMARKS = (1, 0, 2, 3, 5, 4, 6)  # index permutation that swaps subject-left and -right

_SKIN_LIGHT = np.array([0.96, 0.80, 0.69])
_SKIN_DARK = np.array([0.33, 0.22, 0.15])
_HAIR_COLOURS = np.array(
    [
        [0.06, 0.05, 0.05],
        [0.22, 0.13, 0.07],
        [0.45, 0.30, 0.16],
        [0.80, 0.66, 0.40],
        [0.55, 0.22, 0.08],
        [0.62, 0.62, 0.62],
    ]
)
_IRIS_COLOURS = np.array([[0.25, 0.14, 0.07], [0.20, 0.35, 0.55], [0.25, 0.40, 0.25], [0.08, 0.06, 0.05]])


@dataclasses.dataclass(frozen=True)
class Identity:
    scale: float
    skull: tuple  # width, height, depth factors
    jaw_width: float
    chin_length: float
    nose: tuple  # length, width, protrusion factors
    ear_size: float
    eye_spacing: float
    eye_size: float
    brow_thickness: float
    skin: tuple  # RGB 0..1
    hair_style: str
    hair_colour: tuple
    hairline: float  # clip offset: higher = lower hairline
    hair_texture: tuple  # frequency, amplitude
    iris_colour: tuple
    lip_colour: tuple
    parting: float  # -1 / +1: side of the fringe ("side" style); the only asymmetric trait

    def mirrored(self) -> Identity:
        return dataclasses.replace(self, parting=-self.parting)


@dataclasses.dataclass(frozen=True)
class Expression:
    mouth_open: float = 0.0  # 0..1
    smile: float = 0.0  # -0.3..1
    brow_raise: float = 0.0  # -0.5..1
    eye_open: float = 1.0  # 0.5..1
    gaze: tuple = (0.0, 0.0)  # iris offset (x, y) as a fraction of the eye size

    def mirrored(self) -> Expression:
        return dataclasses.replace(self, gaze=(-self.gaze[0], self.gaze[1]))


def sample_identity(rng: np.random.Generator) -> Identity:
    u = rng.uniform
    tone = u(0.0, 1.0)
    skin = (1 - tone) * _SKIN_LIGHT + tone * _SKIN_DARK + rng.normal(0, 0.02, 3)
    hair = _HAIR_COLOURS[rng.integers(len(_HAIR_COLOURS))] * u(0.85, 1.15) + rng.normal(0, 0.02, 3)
    lips = skin * np.array([0.85, 0.55, 0.55]) + rng.normal(0, 0.02, 3)
    return Identity(
        scale=u(0.92, 1.08),
        skull=(u(0.92, 1.08), u(0.94, 1.06), u(0.94, 1.08)),
        jaw_width=u(0.85, 1.1),
        chin_length=u(0.9, 1.12),
        nose=(u(0.8, 1.25), u(0.8, 1.3), u(0.85, 1.2)),
        ear_size=u(0.8, 1.2),
        eye_spacing=u(0.92, 1.08),
        eye_size=u(0.85, 1.2),
        brow_thickness=u(0.7, 1.6),
        skin=tuple(np.clip(skin, 0.05, 1.0)),
        hair_style=HAIR_STYLES[rng.integers(len(HAIR_STYLES))],
        hair_colour=tuple(np.clip(hair, 0.02, 1.0)),
        hairline=u(-0.25, 0.05),
        hair_texture=(u(40.0, 120.0), u(0.1, 0.35)),
        iris_colour=tuple(_IRIS_COLOURS[rng.integers(len(_IRIS_COLOURS))]),
        lip_colour=tuple(np.clip(lips, 0.05, 1.0)),
        parting=float(rng.choice([-1.0, 1.0])),
    )


def sample_expression(rng: np.random.Generator) -> Expression:
    return Expression(
        mouth_open=float(rng.uniform() ** 2),
        smile=float(rng.uniform(-0.3, 1.0)),
        brow_raise=float(rng.uniform(-0.5, 1.0)),
        eye_open=float(rng.uniform(0.55, 1.0)),
        gaze=(float(rng.uniform(-0.35, 0.35)), float(rng.uniform(-0.25, 0.25))),
    )


def _eye_parts(ident: Identity, expr: Expression, side: float) -> list[Part]:
    x = side * 0.031 * ident.eye_spacing
    es, op = ident.eye_size, expr.eye_open
    gx, gy = expr.gaze
    brow_y = -0.019 - 0.005 * expr.brow_raise
    return [
        Part((x, -0.004, -0.074), (0.012 * es, 0.0065 * es * op, 0.008), (0.93, 0.92, 0.90), EYE_WHITE, specular=0.3),
        Part(
            (x + gx * 0.008 * es, -0.004 + gy * 0.004 * op, -0.0795),
            (0.0065 * es, 0.0065 * es * min(1.0, op * 1.2), 0.003),
            ident.iris_colour,
            IRIS,
            specular=0.5,
        ),
        Part(
            (x, brow_y, -0.085),
            (0.017, 0.0035 * ident.brow_thickness, 0.006),
            ident.hair_colour,
            BROW,
            rotation=euler_rotation(rz=side * 8.0),  # outer end lower
            specular=0.0,
        ),
        Part(
            (side * 0.077 * ident.skull[0], 0.005, 0.008),
            (0.009, 0.027 * ident.ear_size, 0.016 * ident.ear_size),
            tuple(np.asarray(ident.skin) * 0.9),
            EAR,
            rotation=euler_rotation(ry=side * 15.0),
        ),
        Part((side * 0.037, 0.022 - 0.004 * expr.smile, -0.056), (0.024, 0.02, 0.022), ident.skin, FACE),  # cheek
        Part((side * 0.011, 0.03 * ident.nose[0], -0.088), (0.008 * ident.nose[1], 0.007, 0.008), ident.skin, NOSE),
    ]


def _hair_parts(ident: Identity) -> list[Part]:
    if ident.hair_style == "bald":
        return []
    freq, amp = ident.hair_texture
    col = ident.hair_colour
    sw, sh, sd = ident.skull
    # Cap over the skull, cut away in front below the hairline and at the ears (a L_y - 0.7 L_z <= d).
    cap_clip = (((0.0, 1.0, -0.7), ident.hairline),)
    grow = 1.06 if ident.hair_style == "curly" else 1.0
    tex = ("checker", freq / 6, amp, 0.0) if ident.hair_style == "curly" else ("rings", freq, amp, 0.0)
    parts = [
        Part(
            (0.0, -0.036, 0.02),
            (0.081 * sw * grow, 0.092 * sh * grow, 0.102 * sd * grow),
            col,
            HAIR,
            clip=cap_clip,
            texture=tex,
            specular=0.15,
        )
    ]
    if ident.hair_style == "long":
        parts.append(
            Part((0.0, 0.045, 0.055), (0.086 * sw, 0.1, 0.07), col, HAIR, clip=(((0.0, 0.0, -1.0), 0.1),), texture=tex)
        )
    elif ident.hair_style == "bun":
        parts.append(
            Part((0.0, -0.08, 0.085), (0.035, 0.035, 0.035), col, HAIR, texture=("stripes_y", freq / 3, amp, 0.0))
        )
    elif ident.hair_style == "side":
        s = ident.parting
        parts.append(
            Part(
                (s * 0.03, -0.068, -0.058),
                (0.05, 0.024, 0.035),
                col,
                HAIR,
                rotation=euler_rotation(rz=s * 20.0),
                texture=tex,
            )
        )
    return parts


def head_parts(ident: Identity, expr: Expression) -> list[Part]:
    """The head's parts in the head frame, in metres at unit ``ident.scale`` (the renderer scales them)."""
    sw, sh, sd = ident.skull
    nl, nw, npro = ident.nose
    skin = ident.skin
    mo, sm = expr.mouth_open, expr.smile
    parts = [
        Part((0.0, -0.03, 0.015), (0.076 * sw, 0.088 * sh, 0.098 * sd), skin, SCALP),
        Part((0.0, -0.035, -0.028), (0.064 * sw, 0.05, 0.062), skin, FACE),  # forehead
        Part(
            (0.0, 0.028, -0.02), (0.066 * ident.jaw_width, 0.072 * ident.chin_length, 0.07), skin, FACE
        ),  # mid/lower face
        Part(
            (0.0, 0.082 * ident.chin_length + 0.006 * mo, -0.045), (0.028 * ident.jaw_width, 0.02, 0.03), skin, FACE
        ),  # chin
        Part((0.0, -0.02, -0.072), (0.055, 0.012, 0.022), skin, FACE),  # brow ridge
        Part(
            (0.0, 0.0, -0.085), (0.009 * nw, 0.024 * nl, 0.012), skin, NOSE, rotation=euler_rotation(rx=-12.0)
        ),  # bridge
        Part((0.0, 0.026 * nl, -0.096 * npro), (0.013 * nw, 0.012, 0.014), skin, NOSE, specular=0.12),  # tip
        Part((0.0, 0.05, -0.086), (0.021 * (1 + 0.15 * sm), 0.0045, 0.008), ident.lip_colour, LIPS, specular=0.15),
        Part(
            (0.0, 0.057 + 0.01 * mo, -0.084),
            (0.019 * (1 + 0.1 * sm), 0.005, 0.008),
            ident.lip_colour,
            LIPS,
            specular=0.15,
        ),
        Part(
            (0.0, 0.054 + 0.005 * mo, -0.085),
            (0.018 * (1 + 0.12 * sm), 0.001 + 0.006 * mo, 0.007),
            (0.25, 0.07, 0.07),
            MOUTH,
        ),
        Part((0.0, 0.11, 0.025), (0.048, 0.075, 0.05), tuple(np.asarray(skin) * 0.85), NECK),
    ]
    parts += _eye_parts(ident, expr, -1.0) + _eye_parts(ident, expr, 1.0)
    parts += _hair_parts(ident)
    return parts


def head_landmarks(ident: Identity, expr: Expression) -> np.ndarray:
    """The LANDMARK_NAMES points (n x 3, head frame), on the surfaces of the parts they name."""
    x_eye = 0.031 * ident.eye_spacing
    nl, _, npro = ident.nose
    mouth_x = 0.021 * (1 + 0.15 * expr.smile)
    pts = np.array(
        [
            [-x_eye, -0.004, -0.082],
            [x_eye, -0.004, -0.082],
            [0.0, -0.012, -0.095],
            [0.0, 0.026 * nl, -0.096 * npro - 0.014],
            [-mouth_x, 0.053, -0.084],
            [mouth_x, 0.053, -0.084],
            [0.0, 0.082 * ident.chin_length + 0.006 * expr.mouth_open + 0.012, -0.07],
        ]
    )
    return pts * ident.scale
