"""Occluder pasting: geometry of the paste, occluded fraction, determinism, severity monotonicity."""

from __future__ import annotations

import numpy as np
import pytest

from hpe_jax.occlusion.library import Occluder, OccluderLibrary
from hpe_jax.occlusion.superimpose import SPOON_LEVEL_SCALES, face_region, occlude_example, paste_occluder


def _square(colour=(255, 0, 0), side=40, name="sq", kind="box"):
    rgba = np.zeros((side, side, 4), np.uint8)
    rgba[..., :3] = colour
    rgba[..., 3] = 255
    return Occluder(name, kind, rgba)


def _grey(h=100, w=120):
    return np.full((h, w, 3), 90, np.uint8)


def test_face_region_ellipse_area_and_mask_passthrough():
    box = (20.0, 10.0, 80.0, 90.0)
    m = face_region((100, 120), box)
    assert abs(m.sum() - np.pi * 30 * 40) / (np.pi * 30 * 40) < 0.02
    ys, xs = np.nonzero(m)
    assert xs.min() >= 20 and xs.max() < 80 and ys.min() >= 10 and ys.max() < 90
    given = np.zeros((100, 120), bool)
    given[5:7, 5:9] = True
    assert face_region((100, 120), box, given).sum() == 8
    with pytest.raises(ValueError, match="face_mask has shape"):
        face_region((100, 120), box, np.zeros((10, 10), bool))


def test_paste_square_size_position_colour_and_fraction():
    img, box = _grey(), (20.0, 10.0, 80.0, 90.0)  # longer side 80
    res = paste_occluder(img, box, _square(), rel_scale=0.5, centre_rel=(0.5, 0.5))
    ys, xs = np.nonzero(res.occluder_mask)
    # 0.5 * 80 = 40 px square centred at (50, 50).
    assert abs(len(xs) - 1600) <= 4 * 40 + 4
    assert abs(xs.mean() + 0.5 - 50) < 1 and abs(ys.mean() + 0.5 - 50) < 1
    inner = res.image[35:65, 35:65]
    assert (inner == (255, 0, 0)).all()
    far = np.ones(img.shape[:2], bool)
    far[25:75, 25:75] = False
    assert (res.image[far] == 90).all()  # nothing outside the occluder changed
    face = face_region(img.shape, box)
    assert res.occluded_fraction == pytest.approx((res.occluder_mask & face).sum() / face.sum())
    assert res.occluder_name == "sq"


def test_rotation_keeps_area_and_clipping_at_the_border_is_fine():
    img, box = _grey(), (20.0, 10.0, 80.0, 90.0)
    a = paste_occluder(img, box, _square(), rel_scale=0.5).occluder_mask.sum()
    b = paste_occluder(img, box, _square(), rel_scale=0.5, angle_deg=45).occluder_mask.sum()
    assert abs(a - b) / a < 0.05
    edge = paste_occluder(img, box, _square(), rel_scale=1.0, centre_rel=(-0.3, -0.1))
    assert 0 < edge.occluder_mask.sum() < 80 * 80
    gone = paste_occluder(img, box, _square(), rel_scale=0.2, centre_rel=(5.0, 5.0))
    assert gone.occluder_mask.sum() == 0 and gone.occluded_fraction == 0.0


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="face_box"):
        paste_occluder(_grey(), (50, 10, 40, 90), _square(), rel_scale=0.5)
    with pytest.raises(ValueError, match="uint8 RGB"):
        paste_occluder(np.zeros((10, 10), np.uint8), (1, 1, 5, 5), _square(), rel_scale=0.5)
    with pytest.raises(ValueError, match="rel_scale"):
        paste_occluder(_grey(), (20, 10, 80, 90), _square(), rel_scale=0)


def _lib():
    occs = [
        _square((255, 0, 0), name="a", kind="spoon"),
        _square((0, 255, 0), 30, name="b", kind="hand"),
        _square((0, 0, 255), 20, name="c", kind="cup"),
    ]
    return OccluderLibrary(None, occs, {}, "x")


def test_occlude_example_is_deterministic_and_respects_kinds():
    img, box, lib = _grey(), (20.0, 10.0, 80.0, 90.0), _lib()
    a = occlude_example(img, box, lib, "ex1", 0)
    b = occlude_example(img, box, lib, "ex1", 0)
    assert a.occluder_name == b.occluder_name and (a.image == b.image).all()
    picks = {occlude_example(img, box, lib, f"ex{i}", 0).occluder_name for i in range(40)}
    assert picks == {"a", "b", "c"}
    assert {occlude_example(img, box, lib, f"ex{i}", 0, kinds=["hand"]).occluder_name for i in range(10)} == {"b"}
    seeds = {occlude_example(img, box, lib, "ex1", s).image.tobytes() for s in range(5)}
    assert len(seeds) > 1


def test_spoon_levels_increase_strictly_on_synthetic_faces(tmp_path, monkeypatch):
    """Mean occluded fraction over 200 synthetic faces rises strictly with the level."""
    from hpe_jax.occlusion import default_library as occluder_library
    from hpe_jax.synthetic.world import render_example

    monkeypatch.setattr(occluder_library, "RECORDINGS_PER_KIND", 1)
    monkeypatch.setattr(occluder_library, "FRAMES_PER_RECORDING", 4)
    lib = occluder_library.default_library(tmp_path / "lib")
    assert len(SPOON_LEVEL_SCALES) == 6 and list(SPOON_LEVEL_SCALES) == sorted(set(SPOON_LEVEL_SCALES))
    means = np.zeros(6)
    n = 200
    for i in range(n):
        r = render_example(0, "test", i).rendering
        for k, s in enumerate(SPOON_LEVEL_SCALES):
            res = occlude_example(
                r.image, r.face_box, lib, f"e{i}", 1, kinds=["spoon"], rel_scale=s, face_mask=r.face_mask
            )
            assert res.occluder_name.startswith("spoon")
            means[k] += res.occluded_fraction / n
    assert np.all(np.diff(means) > 0.01), means
    assert 0.0 < means[0] < means[-1] < 1.0


# ----------------------------------------------------------------------------- recorded placement


def _recording(tmp_path, rect=(60, 80, 100, 120), face=(40, 30, 120, 110)):
    """An .npz RGB-D recording: frame 0 the face plane (1000 mm) before a wall, then an object at 600 mm."""
    h, w = 120, 160
    rgb = np.zeros((3, h, w, 3), np.uint8)
    depth = np.full((3, h, w), 2000, np.uint16)
    rgb[:] = (90, 90, 90)
    x0, y0, x1, y1 = face
    rgb[:, y0:y1, x0:x1] = (180, 150, 130)
    depth[:, y0:y1, x0:x1] = 1000
    for i, colour in ((1, (200, 30, 30)), (2, (30, 200, 30))):
        rx0, ry0, rx1, ry1 = rect if i == 1 else (rect[0] - 20, rect[1] - 40, rect[2] - 20, rect[3] - 40)
        rgb[i, ry0:ry1, rx0:rx1] = colour
        depth[i, ry0:ry1, rx0:rx1] = 600
    np.savez(tmp_path / "rec.npz", rgb=rgb, depth=depth, face_boxes=np.array(face))
    return tmp_path / "rec.npz"


def test_recorded_placement_keeps_the_occluder_where_it_was_recorded(tmp_path):
    from hpe_jax.occlusion.extract import extract_recording
    from hpe_jax.occlusion.superimpose import paste_recorded

    occs = extract_recording(_recording(tmp_path), kind="box", keep_masks=False).occluders
    assert len(occs) == 2
    red = occs[0]
    assert red.meta["face_box"] == [40, 30, 120, 110] and red.meta["crop_box"] == [60, 80, 100, 120]
    img = _grey(200, 200)
    # Target face box twice as wide, as tall: x scales by 2, y by 1. The part of the object below the
    # recorded face box (rows 110-119) is not in the recorded face-box region, so it is not pasted.
    res = paste_recorded(img, (20, 40, 180, 120), red)
    want = np.zeros((200, 200), bool)
    want[90:120, 60:140] = True  # x: 20 + (60 - 40) * 2 .. + 40 * 2; y: 40 + (80 - 30) .. + 30
    iou = (res.occluder_mask & want).sum() / (res.occluder_mask | want).sum()
    assert iou > 0.95, iou
    assert not res.occluder_mask[121:].any()
    np.testing.assert_allclose(res.image[100, 100], (200, 30, 30), atol=2)
    face = face_region(img.shape, (20, 40, 180, 120))
    assert res.occluded_fraction == pytest.approx((res.occluder_mask & face).sum() / face.sum())


def test_recorded_placement_draws_one_frame_per_example_deterministically(tmp_path):
    from hpe_jax.occlusion.extract import extract_recording

    lib = OccluderLibrary(
        None, extract_recording(_recording(tmp_path), kind="box", keep_masks=False).occluders, {}, "x"
    )
    img, box = _grey(200, 200), (20, 40, 180, 160)
    names = set()
    for i in range(12):
        a = occlude_example(img, box, lib, f"ex{i}", 0, placement="recorded")
        b = occlude_example(img, box, lib, f"ex{i}", 0, placement="recorded")
        assert np.array_equal(a.image, b.image) and a.occluder_name == b.occluder_name
        names.add(a.occluder_name)
    assert len(names) == 2  # both recorded frames are used
    with pytest.raises(ValueError, match="placement 'recorded' needs a library cut by hpe_jax.occlusion.extract"):
        occlude_example(img, box, _lib(), "ex0", 0, placement="recorded")
    with pytest.raises(ValueError, match="placement must be one of"):
        occlude_example(img, box, lib, "ex0", 0, placement="centre")
