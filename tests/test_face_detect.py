"""Face detection: NMS, mirrored profile boxes, profile faces on real data, the YuNet model checks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hpe_jax.occlusion import face_detect
from hpe_jax.occlusion.face_detect import PROFILE_CASCADE_PATH, box_iou, detect_faces, make_detector, mirror_boxes, nms


def test_nms_keeps_the_best_of_overlapping_boxes_and_all_disjoint_ones():
    boxes = [(0, 0, 10, 10), (1, 1, 11, 11), (50, 50, 60, 60), (0, 0, 10, 10)]
    scores = [1.0, 3.0, 0.5, 2.0]
    keep = nms(boxes, scores, iou_threshold=0.3)
    assert keep == [1, 2]  # box 1 wins its cluster (IoU with 0 and 3 is 0.68), box 2 overlaps nothing
    assert nms(boxes, scores, iou_threshold=0.99) == [1, 3, 2]  # only the identical boxes 0 and 3 (IoU 1) merge
    assert nms([], []) == []


def test_box_iou():
    assert box_iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert box_iou((0, 0, 10, 10), (10, 0, 20, 10)) == 0.0
    assert box_iou((0, 0, 10, 10), (5, 0, 15, 10)) == pytest.approx(50 / 150)


def test_mirror_boxes_map_back_to_the_original_image():
    w = 100
    img = np.zeros((40, w), np.uint8)
    img[5:15, 10:30] = 255  # a bright box at x 10..30
    mirrored = np.ascontiguousarray(img[:, ::-1])
    ys, xs = np.nonzero(mirrored)
    found = [(int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)]  # found on the mirror
    assert found != [(10, 5, 30, 15)]
    assert mirror_boxes(found, w) == [(10, 5, 30, 15)]
    assert mirror_boxes(mirror_boxes(found, w), w) == found


def test_profile_cascade_is_bundled():
    assert not cv2.CascadeClassifier(str(PROFILE_CASCADE_PATH)).empty()


def test_profile_finds_more_large_yaw_faces_than_frontal_only(aflw_sample):
    from hpe_jax.data.mat_labels import landmark_box, read_pose_mat

    def found(boxes, lb):  # correct: the centre of the landmark box lies inside a detected box
        cx, cy = (lb[0] + lb[2]) / 2, (lb[1] + lb[3]) / 2
        return any(b[0] <= cx <= b[2] and b[1] <= cy <= b[3] for b in boxes)

    hits = {False: 0, True: 0}
    n = 0
    for jpg in sorted(aflw_sample.glob("*.jpg")):
        label = read_pose_mat(jpg.with_suffix(".mat"))
        if abs(float(label["angles"][0])) < 45:  # large yaw only: where the frontal cascade fails
            continue
        n += 1
        rgb = cv2.cvtColor(cv2.imread(str(jpg)), cv2.COLOR_BGR2RGB)
        lb = landmark_box(label["landmarks"])
        for profile in hits:
            hits[profile] += found(detect_faces(rgb, profile=profile), lb)
    assert n >= 10
    assert hits[True] > hits[False], (hits, n)
    assert hits[True] >= 0.4 * n, (hits, n)


def test_profile_boxes_are_merged_not_duplicated(aflw_sample):
    jpgs = sorted(aflw_sample.glob("*.jpg"))[:10]
    for jpg in jpgs:
        boxes = detect_faces(cv2.cvtColor(cv2.imread(str(jpg)), cv2.COLOR_BGR2RGB))
        for i in range(len(boxes)):
            for j in range(i):
                assert box_iou(boxes[i], boxes[j]) <= 0.3, (jpg, boxes)


def test_yunet_missing_model_is_a_clear_error(tmp_path):
    missing = tmp_path / "face_detection_yunet_2023mar.onnx"
    with pytest.raises(FileNotFoundError, match="YuNet model not found.*opencv_zoo"):
        make_detector("yunet", missing)
    with pytest.raises(ValueError, match="--detector-model"):
        make_detector("yunet", None)
    with pytest.raises(ValueError, match="unknown face detector 'mtcnn'"):
        make_detector("mtcnn")
    assert make_detector("haar") is face_detect.detect_faces


def test_yunet_unreadable_model_is_a_clear_error(tmp_path):
    bad = tmp_path / "yunet.onnx"
    bad.write_bytes(b"not an onnx file")
    with pytest.raises(ValueError, match="cannot load this YuNet model"):
        make_detector("yunet", bad)


def test_predict_yunet_without_its_model_is_a_usage_error(tmp_path, capsys):
    from hpe_jax import predict

    missing = tmp_path / "nope.onnx"
    rc = predict.main(["x.jpg", "--out", str(tmp_path / "out"), "--detector", "yunet", "--detector-model", str(missing)])
    err = capsys.readouterr().err
    assert rc == predict.EXIT_USAGE and f"error: {missing}: YuNet model not found" in err
    rc = predict.main(["x.jpg", "--out", str(tmp_path / "out"), "--detector", "yunet"])
    assert rc == predict.EXIT_USAGE and "--detector-model" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
