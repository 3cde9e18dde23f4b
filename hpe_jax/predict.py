"""Head pose of every face in images, folders and videos, with the axes drawn on annotated copies.

Usage::

    python -m hpe_jax.predict INPUT [INPUT ...] --out OUTDIR [--peer fsanet | --checkpoint CKPT]
                              [--box-file F] [--smooth N] [--model-dir D] [--batch-frames B]
                              [--draw-uncertainty]
                              [--detector haar | --detector yunet --detector-model PATH]

INPUT is an image, a video, or a folder (its images and videos, not recursive). Faces come from
OpenCV's Haar cascades, frontal + profile (or YuNet with ``--detector yunet``: see
:mod:`hpe_jax.occlusion.face_detect`) unless a box file lists them: JSON lines
``{"file": NAME, "box": [x0, y0, x1, y1]}`` (one line per face; ``"frame": k`` for a video frame, no
``frame`` on a video line = every frame). NAME matches the input's path or its file name. Each face is
cropped as in evaluation (the model's crop rule around the box) and the faces are predicted in batches.

Writes to OUTDIR:

- ``predictions.jsonl``: one line per face: ``file``, ``frame`` (null for an image), ``face`` (index in
  the frame), ``box``, ``yaw``, ``pitch``, ``roll`` (degrees, AFLW2000-3D convention); for videos also
  ``track`` and, with ``--smooth N > 1``, the unsmoothed ``raw`` angles; and ``uncertainty``: for one of
  our checkpoints ``{"std": {"yaw", "pitch", "roll"}, "entropy": {"yaw", "pitch", "roll"}}``, the standard
  deviation (degrees) and entropy (nats, 0 .. log 66) of each head's 66-bin softmax
  (:mod:`hpe_jax.uncertainty`; for a video, of the frame's own unsmoothed prediction); ``null`` for a peer
  (its ONNX output is the angles only);
- ``<name>_pose.<ext>`` for an image and ``<name>_pose.mp4`` (mp4v) for a video, with box and 3-D axes
  (with ``--draw-uncertainty``, checkpoints only: the std of each angle as a label under the box);
- ``summary.json``: per input, ok / error, faces, frames, outputs.

A bad input (unreadable file, no face found, a video OpenCV cannot decode) is reported and skipped.
Exit status: 0 every input succeeded; 1 at least one input failed (the others were processed);
2 nothing was processed (bad arguments, model or box file cannot be loaded).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Protocol, Sequence

import cv2
import numpy as np

from hpe_jax.checkpoint import CheckpointError
from hpe_jax.data.crops import eval_crop
from hpe_jax.data.errors import DataError
from hpe_jax.data.images import JPEG_SOI, PNG_SIGNATURE, decode_image
from hpe_jax.drawing import draw_pose
from hpe_jax.fsutil import atomic_write_text
from hpe_jax.inference import ExportRunner
from hpe_jax.occlusion.face_detect import DETECTORS, Detector, box_iou, detect_faces, make_detector
from hpe_jax.peers import PeerError, load_peer
from hpe_jax.uncertainty import BinUncertainty

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"}
EXIT_OK, EXIT_SOME_FAILED, EXIT_USAGE = 0, 1, 2


class ItemError(Exception):
    """One input cannot be processed; reported, and the run goes on with the rest."""


class UsageError(Exception):
    """The run cannot start (bad arguments, model or box file)."""


class PosePredictor(Protocol):
    """What predict needs from a model: ``[N, 3]`` (yaw, pitch, roll) degrees of N faces. A predictor
    that also has ``predict_with_uncertainty(images, boxes) -> BinUncertainty`` (our checkpoints) gets
    its uncertainty written and, on request, drawn."""

    name: str

    def predict(self, images_rgb: Sequence[np.ndarray], boxes, landmarks=None) -> np.ndarray: ...


def has_uncertainty(predictor: PosePredictor) -> bool:
    return callable(getattr(predictor, "predict_with_uncertainty", None))


# --------------------------------------------------------------------------------------------- model


def load_predictor(peer: str | None, checkpoint: str | None, model_dir=None, threads: int | None = None) -> PosePredictor:
    """An ONNX peer (default ``fsanet``) or one of our checkpoints."""
    if checkpoint:
        return _checkpoint_predictor(checkpoint)
    try:
        return load_peer(peer or "fsanet", model_dir, threads=threads)
    except PeerError as e:
        raise UsageError(str(e)) from e


class CheckpointPredictor:
    """One of our model exports (:class:`hpe_jax.inference.ExportRunner`) behind the predictor interface.

    Faces are cropped with the evaluation crop of :mod:`hpe_jax.data.crops` (Hopenet's loosened box, k and
    size from the export's ``model.json``), ImageNet-normalised, and decoded with the export's expected-angle
    mode. Batches are padded to powers of two so that jit compiles a few shapes only.
    """

    def __init__(self, path):
        try:
            self.runner = ExportRunner(path)
        except (CheckpointError, OSError, KeyError) as e:
            raise UsageError(f"--checkpoint {path}: {e}") from e
        self.name = str(self.runner.meta.get("name") or Path(path).name)
        self.crop = self.runner.crop

    def _crops(self, images_rgb, boxes) -> np.ndarray:
        return np.stack([eval_crop(img, box, self.crop) for img, box in zip(images_rgb, boxes)])

    def predict(self, images_rgb, boxes, landmarks=None) -> np.ndarray:
        n = len(images_rgb)
        if n == 0:
            return np.zeros((0, 3))
        _, angles = self.runner.run_batched(self._crops(images_rgb, boxes), batch_size=1 << (n - 1).bit_length())
        return angles.astype(np.float64)

    def predict_with_uncertainty(self, images_rgb, boxes, landmarks=None) -> BinUncertainty:
        """The same angles as :meth:`predict` and the bin uncertainty of each face (N >= 1)."""
        n = len(images_rgb)
        _, unc = self.runner.predict_with_uncertainty(self._crops(images_rgb, boxes),
                                                      batch_size=1 << (n - 1).bit_length())
        return unc


def _checkpoint_predictor(checkpoint: str) -> PosePredictor:
    if not Path(checkpoint).exists():
        raise UsageError(f"--checkpoint {checkpoint}: not found")
    return CheckpointPredictor(checkpoint)


# --------------------------------------------------------------------------------------------- inputs


def collect_inputs(paths: Sequence[str]) -> list[Path]:
    """Inputs in order, folders expanded to their images and videos (sorted). Missing paths are kept so
    that they are reported as failed items."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(c for c in p.iterdir() if c.is_file() and c.suffix.lower() in IMAGE_EXTS | VIDEO_EXTS)
            out.extend(found if found else [p])  # an empty folder is reported as a failed item
        else:
            out.append(p)
    return out


class BoxFile:
    """Face boxes from JSON lines ``{"file": ..., "box": [x0, y0, x1, y1], "frame": k?}``."""

    def __init__(self, path):
        self.path = Path(path)
        self.entries: dict[tuple[str, int | None], list[list[float]]] = collections.defaultdict(list)
        try:
            lines = self.path.read_text().splitlines()
        except OSError as e:
            raise UsageError(f"{self.path}: cannot read box file ({e})") from e
        for n, line in enumerate(lines, 1):
            if line.strip():
                self._add(n, line)

    def _add(self, n: int, line: str) -> None:
        try:
            rec = json.loads(line)
            box = [float(v) for v in rec["box"]]
            frame = rec.get("frame")
            frame = None if frame is None else int(frame)
            name = str(rec["file"])
        except (ValueError, KeyError, TypeError) as e:
            raise UsageError(f"{self.path}:{n}: expected {{\"file\": ..., \"box\": [x0, y0, x1, y1]}}, got {line.strip()[:80]!r} ({e})") from e
        if len(box) != 4 or not (box[2] > box[0] and box[3] > box[1]):
            raise UsageError(f"{self.path}:{n}: box must be [x0, y0, x1, y1] with x0 < x1, y0 < y1, got {box}")
        self.entries[(name, frame)].append(box)

    def _keys(self, path: Path) -> list[str]:
        """Names an entry may use for this input: as given, resolved, or the bare file name."""
        return list(dict.fromkeys([str(path), str(path.resolve()), path.name]))

    def lists(self, path: Path) -> bool:
        """Whether the file has any entries (then the detector is not used for it)."""
        keys = set(self._keys(path))
        return any(name in keys for name, _ in self.entries)

    def boxes(self, path: Path, frame: int | None) -> list[list[float]]:
        """All boxes of this image / frame, whichever name the lines used; a video line without
        ``frame`` applies to every frame that has no line of its own."""
        keys = self._keys(path)
        exact = [b for k in keys for b in self.entries.get((k, frame), [])]
        if exact or frame is None:
            return exact
        return [b for k in keys for b in self.entries.get((k, None), [])]


def face_boxes(rgb: np.ndarray, path: Path, frame: int | None, box_file: BoxFile | None,
               detector: Detector = detect_faces) -> list[list[float]]:
    """Boxes of one image or frame: from the box file when it lists this input, else detected."""
    if box_file is not None and box_file.lists(path):
        return box_file.boxes(path, frame)
    return [list(map(float, b)) for b in detector(rgb)]


# --------------------------------------------------------------------------------------------- smoothing


class PoseSmoother:
    """Per-face moving average over the last ``window`` frames; faces are tracked by box IoU.

    Each frame's boxes are matched greedily (highest IoU first, IoU >= ``iou_threshold``) to the tracks
    seen within the last ``window`` frames; unmatched boxes start new tracks. ``window <= 1`` returns the
    raw angles (tracks are still assigned).
    """

    def __init__(self, window: int, iou_threshold: float = 0.3):
        self.window = max(1, int(window))
        self.iou_threshold = iou_threshold
        self.tracks: dict[int, dict] = {}
        self._next_id = 0

    def update(self, frame: int, boxes: Sequence, poses: np.ndarray) -> tuple[list[int], np.ndarray]:
        live = {t: v for t, v in self.tracks.items() if frame - v["last"] <= self.window}
        self.tracks = live
        pairs = sorted(
            ((box_iou(b, v["box"]), i, t) for i, b in enumerate(boxes) for t, v in live.items()), reverse=True
        )
        assigned: dict[int, int] = {}
        used: set[int] = set()
        for iou, i, t in pairs:
            if iou >= self.iou_threshold and i not in assigned and t not in used:
                assigned[i] = t
                used.add(t)
        ids, out = [], np.zeros((len(boxes), 3), np.float64)
        for i, b in enumerate(boxes):
            t = assigned.get(i)
            if t is None:
                t, self._next_id = self._next_id, self._next_id + 1
                self.tracks[t] = {"history": collections.deque(maxlen=self.window)}
            track = self.tracks[t]
            track.update(box=list(b), last=frame)
            track["history"].append(np.asarray(poses[i], np.float64))
            ids.append(t)
            out[i] = np.mean(track["history"], axis=0)
        return ids, out


# --------------------------------------------------------------------------------------------- items


@dataclasses.dataclass
class ItemReport:
    path: str
    kind: str
    ok: bool = False
    error: str = ""
    faces: int = 0
    frames: int = 0
    outputs: list[str] = dataclasses.field(default_factory=list)


class Run:
    """Shared state of one invocation: model, face detector, output dir, box file, timings, predictions."""

    def __init__(self, predictor: PosePredictor, out_dir: Path, box_file: BoxFile | None, smooth: int, batch_frames: int,
                 detector: Detector = detect_faces, draw_uncertainty: bool = False):
        self.predictor, self.out_dir, self.box_file, self.detector = predictor, out_dir, box_file, detector
        self.draw_uncertainty = draw_uncertainty
        self.smooth, self.batch_frames = smooth, max(1, batch_frames)
        self.model_seconds = 0.0
        self.faces = 0
        self._names: set[str] = set()
        self.records: list[dict] = []

    def output_path(self, path: Path, suffix: str) -> Path:
        """``<stem>_pose<suffix>`` in the output dir, made unique within this run."""
        base, k = f"{path.stem}_pose", 1
        name = base + suffix
        while name in self._names:
            k += 1
            name = f"{base}_{k}{suffix}"
        self._names.add(name)
        return self.out_dir / name

    def predict(self, frames: Sequence[np.ndarray], boxes_per_frame: Sequence[list]) -> tuple[list[np.ndarray], list[list]]:
        """One batched model call for all faces of several frames: per frame ``[n_faces, 3]`` angles and
        the faces' uncertainty records (:meth:`BinUncertainty.records`; None when the model has none)."""
        images = [f for f, bs in zip(frames, boxes_per_frame) for _ in bs]
        boxes = [np.asarray(b, np.float64) for bs in boxes_per_frame for b in bs]
        t0 = time.perf_counter()
        uncs: list = [None] * len(boxes)
        if not boxes:
            poses = np.zeros((0, 3))
        elif has_uncertainty(self.predictor):
            unc = self.predictor.predict_with_uncertainty(images, boxes, None)
            poses, uncs = unc.angles, unc.records()
        else:
            poses = self.predictor.predict(images, boxes, None)
        self.model_seconds += time.perf_counter() - t0
        self.faces += len(boxes)
        splits = np.cumsum([len(bs) for bs in boxes_per_frame])[:-1]
        bounds = [0, *splits.tolist(), len(boxes)]
        return (np.split(np.asarray(poses, np.float64).reshape(-1, 3), splits),
                [uncs[a:b] for a, b in zip(bounds[:-1], bounds[1:])])

    def record(self, path: Path, frame, face: int, box, pose, track=None, raw=None, uncertainty=None) -> None:
        rec = {"file": str(path), "frame": frame, "face": face, "box": [round(float(v), 2) for v in box]}
        rec.update(yaw=float(pose[0]), pitch=float(pose[1]), roll=float(pose[2]))
        if track is not None:
            rec["track"] = int(track)
        if raw is not None:
            rec["raw"] = {"yaw": float(raw[0]), "pitch": float(raw[1]), "roll": float(raw[2])}
        rec["uncertainty"] = uncertainty
        self.records.append(rec)

    def annotate(self, rgb: np.ndarray, boxes, poses, uncertainties) -> np.ndarray:
        stds = [u["std"] if (self.draw_uncertainty and u) else None for u in uncertainties]
        return _annotate(rgb, boxes, poses, stds)


def _annotate(rgb: np.ndarray, boxes, poses, stds=None) -> np.ndarray:
    out = rgb.copy()
    for b, p, sd in zip(boxes, poses, stds or [None] * len(boxes)):
        draw_pose(out, b, *p, copy=False, std=None if sd is None else (sd["yaw"], sd["pitch"], sd["roll"]))
    return out


def _read_image(path: Path) -> np.ndarray:
    """JPEG/PNG bytes through the builders' decoder (a truncated file is an error, not grey rows);
    other formats through OpenCV."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ItemError(f"cannot read ({e.strerror})") from None
    if data.startswith((JPEG_SOI, PNG_SIGNATURE)):
        try:
            return decode_image(data, str(path))
        except DataError as e:
            raise ItemError(str(e).removeprefix(f"{path}: ")) from None
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None:
        raise ItemError("not a readable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def process_image(run: Run, path: Path) -> ItemReport:
    report = ItemReport(str(path), "image", frames=1)
    rgb = _read_image(path)
    boxes = face_boxes(rgb, path, None, run.box_file, run.detector)
    if not boxes:
        raise ItemError("no face found")
    (poses,), (uncs,) = run.predict([rgb], [boxes])
    out_path = run.output_path(path, path.suffix.lower() if path.suffix.lower() in IMAGE_EXTS else ".png")
    if not cv2.imwrite(str(out_path), cv2.cvtColor(run.annotate(rgb, boxes, poses, uncs), cv2.COLOR_RGB2BGR)):
        raise ItemError(f"cannot write {out_path}")
    for k, (b, p, u) in enumerate(zip(boxes, poses, uncs)):
        run.record(path, None, k, b, p, uncertainty=u)
    report.ok, report.faces, report.outputs = True, len(boxes), [str(out_path)]
    return report


def _read_frames(cap, n: int) -> list[np.ndarray]:
    frames = []
    while len(frames) < n:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    return frames


def process_video(run: Run, path: Path) -> ItemReport:
    report = ItemReport(str(path), "video")
    cap = cv2.VideoCapture(str(path))
    try:
        first = _read_frames(cap, 1) if cap.isOpened() else []
        if not first:
            raise ItemError("cannot decode video (not a video, or a codec this OpenCV build lacks)")
        fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
        fps = fps if 0 < fps < 1000 else 25.0
        h, w = first[0].shape[:2]
        out_path = run.output_path(path, ".mp4")
        # cv2 picks the container from the extension, so the partial file keeps ".mp4".
        partial = out_path.with_name("." + out_path.stem + ".partial.mp4")
        writer = cv2.VideoWriter(str(partial), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise ItemError(f"cannot open an mp4v video writer for {out_path}")
        try:
            _video_frames(run, path, cap, first, writer, report)
        except BaseException:
            writer.release()
            partial.unlink(missing_ok=True)
            raise
        writer.release()
        if report.faces == 0:
            partial.unlink(missing_ok=True)
            raise ItemError(f"no face found in any of {report.frames} frames")
        os.replace(partial, out_path)
        report.ok, report.outputs = True, [str(out_path)]
        return report
    finally:
        cap.release()


def _video_frames(run: Run, path: Path, cap, first: list, writer, report: ItemReport) -> None:
    """Detect, predict (``batch_frames`` frames per model call), smooth, draw and write every frame."""
    smoother = PoseSmoother(run.smooth)
    chunk = first + _read_frames(cap, run.batch_frames - 1)
    while chunk:
        boxes = [face_boxes(f, path, report.frames + i, run.box_file, run.detector) for i, f in enumerate(chunk)]
        poses, uncs = run.predict(chunk, boxes)
        for frame_rgb, bs, ps, us in zip(chunk, boxes, poses, uncs):
            idx = report.frames
            tracks, smoothed = smoother.update(idx, bs, ps)
            for k in range(len(bs)):
                raw = ps[k] if run.smooth > 1 else None
                run.record(path, idx, k, bs[k], smoothed[k], track=tracks[k], raw=raw, uncertainty=us[k])
            writer.write(cv2.cvtColor(run.annotate(frame_rgb, bs, smoothed, us), cv2.COLOR_RGB2BGR))
            report.frames += 1
            report.faces += len(bs)
        chunk = _read_frames(cap, run.batch_frames)


def process_item(run: Run, path: Path) -> ItemReport:
    """One input; any per-item failure becomes a report with ``ok=False``."""
    ext = path.suffix.lower()
    kind = "video" if ext in VIDEO_EXTS else "image"
    try:
        if path.is_dir():
            raise ItemError("folder holds no image or video files")
        if not path.is_file():
            raise ItemError("file not found")
        if ext not in IMAGE_EXTS | VIDEO_EXTS:
            raise ItemError(f"unsupported file type {ext or '(none)'!r}")
        return process_video(run, path) if kind == "video" else process_image(run, path)
    except ItemError as e:
        return ItemReport(str(path), kind, ok=False, error=str(e))
    except (ValueError, OSError) as e:  # e.g. a box-file box outside the image: this item only
        return ItemReport(str(path), kind, ok=False, error=f"{type(e).__name__}: {e}")


# --------------------------------------------------------------------------------------------- CLI


def run_predict(inputs: Sequence[str], out_dir, predictor: PosePredictor, box_file: BoxFile | None = None,
                smooth: int = 1, batch_frames: int = 16, log=print, detector: Detector = detect_faces,
                draw_uncertainty: bool = False) -> list[ItemReport]:
    """Process every input; writes ``predictions.jsonl``, annotated files and ``summary.json``
    (``draw_uncertainty``: the std label on faces whose predictor gives one)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = Run(predictor, out_dir, box_file, smooth, batch_frames, detector, draw_uncertainty)
    t0 = time.perf_counter()
    reports = []
    for path in collect_inputs(inputs):
        r = process_item(run, path)
        reports.append(r)
        log(f"{'ok    ' if r.ok else 'FAILED'} {r.path}: " + (f"{r.faces} face(s), {r.frames} frame(s)" if r.ok else r.error))
    wall = time.perf_counter() - t0
    atomic_write_text(out_dir / "predictions.jsonl", "".join(json.dumps(rec) + "\n" for rec in run.records))
    atomic_write_text(out_dir / "summary.json", json.dumps([dataclasses.asdict(r) for r in reports], indent=1) + "\n")
    failed = sum(not r.ok for r in reports)
    model_rate = run.faces / run.model_seconds if run.model_seconds > 0 else 0.0
    log(
        f"{len(reports) - failed} of {len(reports)} input(s) ok, {failed} failed; {run.faces} face(s) with "
        f"{predictor.name}: {model_rate:.1f} faces/s in the model, {run.faces / max(wall, 1e-9):.1f} faces/s end to end"
    )
    return reports


def _parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m hpe_jax.predict", description=__doc__.split("\n\n")[0],
                                epilog="Exit status: 0 all inputs ok, 1 some input failed, 2 nothing processed.")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="image, video or folder")
    p.add_argument("--out", required=True, help="output folder")
    model = p.add_mutually_exclusive_group()
    model.add_argument("--peer", help="registered ONNX peer (default fsanet)")
    model.add_argument("--checkpoint", help="one of our checkpoints (directory)")
    p.add_argument("--model-dir", help="peer model dir (default $HPE_PEER_DIR or ../shared/models)")
    p.add_argument("--box-file", help="JSON lines of face boxes instead of detection")
    p.add_argument("--detector", choices=DETECTORS, default="haar",
                   help="face detector: haar (OpenCV's frontal + profile cascades, bundled) or yunet (needs --detector-model)")
    p.add_argument("--detector-model", metavar="PATH",
                   help="YuNet ONNX file, face_detection_yunet_2023mar.onnx from opencv_zoo (MIT)")
    p.add_argument("--smooth", type=int, default=1, help="video: moving average over N frames per face track")
    p.add_argument("--batch-frames", type=int, default=16, help="video frames per model call")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--draw-uncertainty", action="store_true",
                   help="checkpoints: draw each angle's predicted std (deg) as a label under the box")
    return p.parse_args(argv)


def _load_detector(name: str, model_path) -> Detector:
    try:
        return make_detector(name, model_path)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(str(e)) from e


def main(argv=None) -> int:
    args = _parse_args(sys.argv[1:] if argv is None else argv)
    try:
        box_file = BoxFile(args.box_file) if args.box_file else None
        detector = _load_detector(args.detector, args.detector_model)
        predictor = load_predictor(args.peer, args.checkpoint, args.model_dir, args.threads)
        if args.draw_uncertainty and not has_uncertainty(predictor):
            raise UsageError(f"--draw-uncertainty needs --checkpoint: {predictor.name} gives no uncertainty")
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    reports = run_predict(args.inputs, args.out, predictor, box_file, args.smooth, args.batch_frames, detector=detector,
                          draw_uncertainty=args.draw_uncertainty)
    if not any(r.ok for r in reports):
        return EXIT_USAGE  # nothing processed
    return EXIT_OK if all(r.ok for r in reports) else EXIT_SOME_FAILED


if __name__ == "__main__":
    sys.exit(main())
