"""python -m hpe_jax.predict: images, a folder, a video, a box file, per-item failures and exit codes."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from hpe_jax import predict
from hpe_jax.predict import PoseSmoother, box_iou

# Near-frontal AFLW2000 samples (|yaw| < 15 deg) that the Haar cascade finds exactly once.
FRONTAL = ("image00014", "image00047")
N_FRAMES = 5


def _write_video(path, frame_bgr, n):
    """A small mp4v clip of the frame drifting right by 3 px per frame (edges replicated, no wrap-around)."""
    h, w = frame_bgr.shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
    assert writer.isOpened(), "mp4v VideoWriter unavailable in this OpenCV build"
    for i in range(n):
        m = np.float32([[1, 0, 3 * i], [0, 1, 0]])
        writer.write(cv2.warpAffine(frame_bgr, m, (w, h), borderMode=cv2.BORDER_REPLICATE))
    writer.release()


@pytest.fixture(scope="module")
def inputs(aflw_sample, tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    for stem in FRONTAL:
        shutil.copy(aflw_sample / f"{stem}.jpg", d / f"{stem}.jpg")
    (d / "broken.jpg").write_bytes(b"this is not a jpeg")
    cv2.imwrite(str(d / "blank.png"), np.full((240, 320, 3), 127, np.uint8))  # nothing face-like
    (d / "garbage.mp4").write_bytes(b"\x00not a video" * 64)
    _write_video(d / "clip.mp4", cv2.imread(str(d / f"{FRONTAL[0]}.jpg")), N_FRAMES)
    return d


@pytest.fixture(scope="module")
def model_dir(fsanet_dir):
    pytest.importorskip("onnxruntime")
    return fsanet_dir


def _records(out):
    return [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]


def test_folder_with_bad_items_reports_them_and_processes_the_rest(inputs, model_dir, aflw_sample, tmp_path, capsys):
    from hpe_jax.data.mat_labels import landmark_box, read_pose_mat

    out = tmp_path / "out"
    rc = predict.main([str(inputs), "--out", str(out), "--model-dir", str(model_dir), "--threads", "1", "--smooth", "3"])
    log = capsys.readouterr().out
    assert rc == predict.EXIT_SOME_FAILED
    summary = {r["path"].rsplit("/", 1)[-1]: r for r in json.loads((out / "summary.json").read_text())}
    assert summary["broken.jpg"]["error"] == "not a readable image"
    assert summary["blank.png"]["error"] == "no face found"
    assert "cannot decode video" in summary["garbage.mp4"]["error"]
    assert all(summary[f"{s}.jpg"]["ok"] for s in FRONTAL) and summary["clip.mp4"]["ok"]
    assert "FAILED" in log and "faces/s" in log

    recs = _records(out)
    for stem in FRONTAL:
        (rec,) = [r for r in recs if r["file"].endswith(f"{stem}.jpg")]
        assert rec["frame"] is None and rec["face"] == 0
        assert all(abs(rec[a]) < 120 for a in ("yaw", "pitch", "roll"))
        # The detected box is the labelled face: it contains the centre of the landmark box.
        lb = landmark_box(read_pose_mat(aflw_sample / f"{stem}.mat")["landmarks"])
        x0, y0, x1, y1 = rec["box"]
        assert x0 < (lb[0] + lb[2]) / 2 < x1 and y0 < (lb[1] + lb[3]) / 2 < y1
        # Annotated copy: same size as the input, with something drawn on it.
        src = cv2.imread(str(inputs / f"{stem}.jpg"))
        drawn = cv2.imread(str(out / f"{stem}_pose.jpg"))
        assert drawn is not None and drawn.shape == src.shape and np.abs(drawn.astype(int) - src).max() > 100

    video = [r for r in recs if r["file"].endswith("clip.mp4")]
    assert sorted({r["frame"] for r in video}) == list(range(N_FRAMES))
    main_track = [r for r in video if r["track"] == video[0]["track"]]
    assert len(main_track) == N_FRAMES  # one face followed through the drift
    # Smoothing: the reported angle of frame k is the mean of the raw angles of frames max(0, k-2)..k.
    raw = np.array([[r["raw"][a] for a in ("yaw", "pitch", "roll")] for r in main_track])
    smoothed = np.array([[r[a] for a in ("yaw", "pitch", "roll")] for r in main_track])
    for k in range(N_FRAMES):
        np.testing.assert_allclose(smoothed[k], raw[max(0, k - 2): k + 1].mean(axis=0), atol=1e-9)

    cap = cv2.VideoCapture(str(out / "clip_pose.mp4"))
    n, ok = 0, True
    while ok:
        ok, frame = cap.read()
        n += ok
        if ok:
            assert frame.shape == (450, 450, 3)
    assert n == N_FRAMES
    assert not list(out.glob(".*partial*")) and not list(out.glob("*.tmp"))
    assert not (out / "garbage_pose.mp4").exists()


def test_box_file_replaces_detection_and_all_ok_exits_0(inputs, model_dir, tmp_path):
    boxes = tmp_path / "boxes.jsonl"
    lines = [{"file": "blank.png", "box": [100, 60, 220, 180]},  # a given box is used even without a face
             {"file": str(inputs / "image00014.jpg"), "box": [110, 120, 350, 360]},
             {"file": "image00014.jpg", "box": [10, 10, 60, 60]},  # second face in the same image
             {"file": "clip.mp4", "frame": 1, "box": [110, 120, 350, 360]}]
    boxes.write_text("".join(json.dumps(x) + "\n" for x in lines))
    out = tmp_path / "out"
    rc = predict.main([str(inputs / "blank.png"), str(inputs / "image00014.jpg"), str(inputs / "clip.mp4"),
                       "--out", str(out), "--box-file", str(boxes), "--model-dir", str(model_dir), "--threads", "1"])
    assert rc == predict.EXIT_OK
    recs = _records(out)
    assert [r["box"] for r in recs if r["file"].endswith("blank.png")] == [[100, 60, 220, 180]]
    assert [r["box"] for r in recs if r["file"].endswith("image00014.jpg")] == [[110, 120, 350, 360], [10, 10, 60, 60]]
    video = [r for r in recs if r["file"].endswith("clip.mp4")]
    assert [(r["frame"], r["box"]) for r in video] == [(1, [110, 120, 350, 360])]  # listed frames only
    assert "raw" not in video[0]  # no smoothing requested


def test_bad_box_file_is_a_usage_error(tmp_path, capsys):
    boxes = tmp_path / "boxes.jsonl"
    boxes.write_text('{"file": "a.jpg", "box": [0, 0, 10, 10]}\n{"file": "b.jpg", "box": [5, 5, 1, 1]}\n')
    rc = predict.main(["whatever.jpg", "--out", str(tmp_path / "out"), "--box-file", str(boxes)])
    assert rc == predict.EXIT_USAGE and f"{boxes}:2" in capsys.readouterr().err


def test_missing_checkpoint_is_a_usage_error(tmp_path, capsys):
    rc = predict.main(["x.jpg", "--out", str(tmp_path / "out"), "--checkpoint", str(tmp_path / "nope")])
    assert rc == predict.EXIT_USAGE and "nope" in capsys.readouterr().err


def test_smoother_tracks_by_iou_and_averages_each_track():
    sm = PoseSmoother(window=2)
    a, b = [0, 0, 10, 10], [100, 100, 110, 110]
    ids0, out0 = sm.update(0, [a, b], np.array([[10.0, 0, 0], [-10.0, 0, 0]]))
    # Frame 1: the faces come in the other order and have moved by 1 px; each keeps its track.
    ids1, out1 = sm.update(1, [[101, 100, 111, 110], [1, 0, 11, 10]], np.array([[-20.0, 0, 0], [30.0, 0, 0]]))
    assert ids1 == [ids0[1], ids0[0]]
    np.testing.assert_allclose(out1[:, 0], [-15.0, 20.0])
    # Window 2: frame 2 averages frames 1 and 2 only.
    _, out2 = sm.update(2, [[1, 0, 11, 10]], np.array([[50.0, 0, 0]]))
    np.testing.assert_allclose(out2[0, 0], 40.0)
    assert box_iou(a, a) == 1.0 and box_iou(a, b) == 0.0
    assert box_iou([0, 0, 10, 10], [5, 0, 15, 10]) == pytest.approx(50 / 150)


def test_no_input_ok_exits_2(model_dir, tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    (d / "broken.jpg").write_bytes(b"this is not a jpeg")
    rc = predict.main([str(d), "--out", str(tmp_path / "out"), "--model-dir", str(model_dir), "--threads", "1"])
    assert rc == predict.EXIT_USAGE


def test_truncated_jpeg_is_a_failed_item_not_a_prediction_on_grey(model_dir, aflw_sample, tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    data = (aflw_sample / f"{FRONTAL[0]}.jpg").read_bytes()
    (d / "cut.jpg").write_bytes(data[: int(len(data) * 0.85)])  # OpenCV alone decodes it with grey rows
    rc = predict.main([str(d), "--out", str(tmp_path / "out"), "--model-dir", str(model_dir), "--threads", "1"])
    assert rc == predict.EXIT_USAGE
    (item,) = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert not item["ok"] and "truncated JPEG" in item["error"]
    assert not _records(tmp_path / "out")


# ------------------------------------------------------------------ uncertainty (our checkpoints)


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    from flax import nnx

    from hpe_jax.checkpoint import export_model, model_record
    from hpe_jax.model import create_model

    model = create_model(18, seed=5)
    _, params, stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    meta = model_record(18, 32)
    return export_model(tmp_path_factory.mktemp("predict") / "model", params.to_pure_dict(), stats.to_pure_dict(), meta)


def _uncertainty_inputs(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "faces.png"), img)
    boxes = tmp_path / "boxes.jsonl"
    lines = [{"file": "faces.png", "box": [10, 10, 70, 70]}, {"file": "faces.png", "box": [80, 20, 150, 100]}]
    boxes.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return tmp_path / "faces.png", boxes


def test_checkpoint_predictions_carry_the_bin_uncertainty_and_can_draw_it(tiny_export, tmp_path):
    from hpe_jax.data.crops import eval_crop
    from hpe_jax.inference import ExportRunner
    from hpe_jax.uncertainty import bin_uncertainty

    image, boxes = _uncertainty_inputs(tmp_path)
    plain, drawn = tmp_path / "plain", tmp_path / "drawn"
    for out, extra in ((plain, []), (drawn, ["--draw-uncertainty"])):
        rc = predict.main([str(image), "--out", str(out), "--checkpoint", str(tiny_export), "--box-file", str(boxes), *extra])
        assert rc == predict.EXIT_OK
    recs = _records(plain)
    assert len(recs) == 2 and _records(drawn) == recs  # drawing changes the picture, not the numbers

    # Independently: the export's forward on the same crops, its logits through hpe_jax.uncertainty.
    runner = ExportRunner(tiny_export)
    rgb = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
    crops = np.stack([eval_crop(rgb, np.asarray(r["box"], np.float64), runner.crop) for r in recs])
    _, logits = runner.forward(crops)
    want = bin_uncertainty(logits)
    _, angles = runner.run_batched(crops, batch_size=2)
    for i, rec in enumerate(recs):
        np.testing.assert_allclose([rec[a] for a in ("yaw", "pitch", "roll")], angles[i], atol=1e-4)
        u = rec["uncertainty"]
        assert set(u) == {"std", "entropy"}
        np.testing.assert_allclose([u["std"][a] for a in ("yaw", "pitch", "roll")], want.std[i], rtol=1e-4)
        np.testing.assert_allclose([u["entropy"][a] for a in ("yaw", "pitch", "roll")], want.entropy[i], rtol=1e-4)
        assert all(0 < u["entropy"][a] <= np.log(66) + 1e-6 for a in u["entropy"])
    assert not np.allclose(want.std[0], want.std[1])  # two different faces, two different spreads

    a = cv2.imread(str(plain / "faces_pose.png")).astype(int)
    b = cv2.imread(str(drawn / "faces_pose.png")).astype(int)
    below = b[71:, 10:70] != a[71:, 10:70]  # the std label goes under the first box
    assert below.any() and (b[:10] == a[:10]).all()


def test_peer_predictions_have_null_uncertainty_and_cannot_draw_it(inputs, model_dir, tmp_path, capsys):
    boxes = tmp_path / "boxes.jsonl"
    boxes.write_text(json.dumps({"file": "image00014.jpg", "box": [110, 120, 350, 360]}) + "\n")
    out = tmp_path / "out"
    rc = predict.main([str(inputs / "image00014.jpg"), "--out", str(out), "--box-file", str(boxes),
                       "--model-dir", str(model_dir), "--threads", "1"])
    assert rc == predict.EXIT_OK
    (rec,) = _records(out)
    assert "uncertainty" in rec and rec["uncertainty"] is None
    rc = predict.main([str(inputs / "image00014.jpg"), "--out", str(tmp_path / "out2"), "--box-file", str(boxes),
                       "--model-dir", str(model_dir), "--threads", "1", "--draw-uncertainty"])
    err = capsys.readouterr().err
    assert rc == predict.EXIT_USAGE and err.startswith("error: --draw-uncertainty") and "--checkpoint" in err
    assert not (tmp_path / "out2").exists()
