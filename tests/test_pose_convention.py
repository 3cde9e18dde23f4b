"""The renderer's pose convention is AFLW2000-3D's ``Pose_Para``, proven on the real sample.

Two independent checks on the real data: (1) un-rotating every sample's 3-D landmarks (``pt3d_68``)
by ``rotation_matrix`` must give ONE consistent face shape, far better than any other rotation order or
sign choice; (2) image-space sign relations (nose vs eyes for yaw and pitch, eye-line slope for roll)
measured on the real landmarks must hold for the renderer's projected landmarks too.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hpe_jax.core.pose import rot_x, rot_y, rot_z, rotation_matrix
from hpe_jax.data.mat_labels import angles_from_mat, load_mat
from hpe_jax.synthetic import head as head_model
from hpe_jax.synthetic.render import Scene, dataset_camera, render

RIGHT_EYE, LEFT_EYE, NOSE_TIP, MOUTH = slice(36, 42), slice(42, 48), 30, slice(48, 68)  # 68-point scheme


def _real(aflw_sample):
    mats = sorted(aflw_sample.glob("*.mat"))
    assert len(mats) >= 100
    out = []
    for m in mats:
        mat = load_mat(m)
        out.append((angles_from_mat(mat, m), np.asarray(mat["pt3d_68"], np.float64)))
    return out


def cues(right_eye, left_eye, nose, mouth):
    """(nose x offset from the eye midpoint / eye distance, eye-line slope deg, nose position from the
    eye line towards the mouth, as a fraction of the eye-to-mouth distance); image coordinates."""
    mid = (right_eye + left_eye) / 2
    d = left_eye - right_eye
    axis = mouth - mid
    return (
        (nose[0] - mid[0]) / np.linalg.norm(d),
        np.degrees(np.arctan2(d[1], d[0])),
        np.dot(nose - mid, axis) / np.dot(axis, axis),
    )


def _shape_dispersion(samples, make_R) -> float:
    """RMS spread of the un-rotated, normalised landmark shapes around their mean."""
    shapes = []
    for (yaw, pitch, roll), pts in samples:
        # pt3d_68: x right, y down (image), z TOWARDS the camera -> camera frame (x, y, -z).
        q = np.stack([pts[0], pts[1], -pts[2]], axis=1)
        q -= q.mean(0)
        q /= np.sqrt((q**2).sum(1).mean())
        shapes.append(q @ make_R(yaw, pitch, roll))  # rows: R^T q
    shapes = np.array(shapes)
    return float(np.sqrt(((shapes - shapes.mean(0)) ** 2).sum(-1).mean()))


def test_rotation_matrix_explains_real_pt3d_best(aflw_sample):
    samples = _real(aflw_sample)
    ours = _shape_dispersion(samples, rotation_matrix)
    orders = ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"]
    alternatives = []
    for order, signs in itertools.product(orders, itertools.product((1, -1), repeat=3)):

        def make(y, p, r, order=order, signs=signs):
            mats = {
                "x": rot_x(signs[1] * np.radians(p)),
                "y": rot_y(signs[0] * np.radians(y)),
                "z": rot_z(signs[2] * np.radians(r)),
            }
            return mats[order[0]] @ mats[order[1]] @ mats[order[2]]

        if order == "xyz" and signs == (1, -1, 1):
            assert abs(_shape_dispersion(samples, make) - ours) < 1e-9  # the same convention, re-derived
            continue
        alternatives.append(_shape_dispersion(samples, make))
    assert ours < 0.12, ours
    assert ours * 3 < min(alternatives), (ours, min(alternatives))


def _real_cues(aflw_sample):
    rows = []
    for pose, pts in _real(aflw_sample):
        lm = pts[:2].T
        rows.append((*pose, *cues(lm[RIGHT_EYE].mean(0), lm[LEFT_EYE].mean(0), lm[NOSE_TIP], lm[MOUTH].mean(0))))
    return np.array(rows)


def _check_relations(rows, min_agree: float):
    yaw, pitch, roll, nose_dx, slope, nose_t = rows.T
    s = (np.abs(pitch) < 25) & (np.abs(roll) < 25) & (np.abs(yaw) > 8) & (np.abs(yaw) < 99)
    assert s.sum() >= 10
    assert np.mean(np.sign(yaw[s]) == -np.sign(nose_dx[s])) >= min_agree  # +yaw: nose to the image left
    s = (np.abs(pitch) < 25) & (np.abs(yaw) < 30) & (np.abs(roll) > 5)
    assert s.sum() >= 10
    assert np.mean(np.sign(roll[s]) == np.sign(slope[s])) >= min_agree  # +roll: clockwise in the image
    s = (np.abs(roll) < 25) & (np.abs(yaw) < 30) & (np.abs(pitch) < 45)
    assert s.sum() >= 10
    assert np.corrcoef(pitch[s], nose_t[s])[0, 1] < -0.6  # +pitch: nose tip nearer the eye line (head up)


def test_real_sample_sign_relations(aflw_sample):
    _check_relations(_real_cues(aflw_sample), min_agree=0.95)


def test_renderer_obeys_the_real_sign_relations():
    rng = np.random.default_rng(0)
    cam = dataset_camera(96)
    ident = head_model.sample_identity(np.random.default_rng(1))
    rows = []
    for _ in range(150):
        pose = (rng.uniform(-60, 60), rng.uniform(-35, 35), rng.uniform(-35, 35))
        r = render(ident, head_model.Expression(), pose, Scene(), cam)
        lm = r.landmarks
        mouth = (lm[4] + lm[5]) / 2
        rows.append((*pose, *cues(lm[0], lm[1], lm[3], mouth)))
    _check_relations(np.array(rows), min_agree=0.95)


@pytest.mark.parametrize("pose", [(35.0, 10.0, 20.0), (-70.0, -20.0, 5.0), (10.0, 40.0, -30.0)])
def test_horizontal_flip_is_minus_yaw_same_pitch_minus_roll(pose):
    ident = head_model.sample_identity(np.random.default_rng(7))
    ident = head_model.Identity(**{**ident.__dict__, "hair_style": "side"})  # the asymmetric style
    expr = head_model.Expression(mouth_open=0.3, smile=0.5, gaze=(0.3, 0.1))
    scene = Scene(head_position=(0.012, -0.01, 0.8), light_dir=(0.6, -0.3, -1.0))
    cam = dataset_camera(96)
    a = render(ident, expr, pose, scene, cam)
    yaw, pitch, roll = pose
    b = render(ident.mirrored(), expr.mirrored(), (-yaw, pitch, -roll), scene.mirrored(), cam)
    flip = lambda m: m[:, ::-1]
    for ma, mb in ((a.head_mask, b.head_mask), (a.face_mask, b.face_mask)):
        iou = (flip(ma) & mb).sum() / (flip(ma) | mb).sum()
        assert iou > 0.98, iou
    lm_flipped = np.stack([cam.width - a.landmarks[:, 0], a.landmarks[:, 1]], 1)[list(head_model.MIRROR_LANDMARKS)]
    np.testing.assert_allclose(lm_flipped, b.landmarks, atol=1e-3)
    both = flip(a.head_mask) & b.head_mask
    diff = np.abs(flip(a.image).astype(int) - b.image.astype(int))[both]
    assert np.median(diff) <= 1 and diff.mean() < 3.0
    # And the un-mirrored head at the flipped pose is NOT the flip (the test can fail).
    c = render(ident, expr, (yaw, pitch, roll), scene.mirrored(), cam)
    assert (flip(a.head_mask) ^ c.head_mask).sum() > (flip(a.head_mask) ^ b.head_mask).sum()
