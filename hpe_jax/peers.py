"""Published head-pose models ("peers") run on this project's protocol, from their authors' weights.

A peer is a set of model files plus the preprocessing it was trained with (:class:`PeerSpec`): crop rule
relative to the face box or the landmarks, input size and layout, channel order, normalisation, the
output convention and the batch handling. Several files form an ensemble whose outputs are averaged
(FSA-Net's usual protocol). Predictions always come back as ``[N, 3]`` (yaw, pitch, roll) in degrees,
AFLW2000-3D ``Pose_Para`` convention, so they are scored by the same code, on the same filtered samples,
as our own models: a sample is dropped when one of its LABELS is outside [-99, 99); predictions are
neither filtered nor clipped nor wrapped (WHENet's yaw covers [-180, 180): a frontal face predicted at
170 costs its full error; see :mod:`hpe_jax.evaluate`).

Registered: ``fsanet`` (FSA-Net, two-model ensemble, 64 px BGR) and ``whenet`` (WHENet, 224 px RGB raw
0..255, normalised inside the model). A further model is one :class:`PeerSpec` and :func:`register_peer`.

Command line::

    python -m hpe_jax.peers list
    python -m hpe_jax.peers evaluate --peer fsanet --dataset aflw2000_3d/clean [--data-dir D] [--split test]
    python -m hpe_jax.peers evaluate --peer whenet --dataset-dir ../shared/data/aflw2000_sample

onnxruntime is an optional dependency (``pip install 'hpe_jax[peers]'``); it is imported only when a
peer is loaded.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Iterable, Iterator, Literal, Sequence

import cv2
import numpy as np

from hpe_jax import results
from hpe_jax.bins import in_range_mask
from hpe_jax.data.datasets import open_source
from hpe_jax.data.images import decode_image, read_image
from hpe_jax.data.mat_labels import landmark_box, read_pose_mat
from hpe_jax.evaluate import mae_metrics
from hpe_jax.fsutil import atomic_write_text
from hpe_jax.paths import shared_dir

ANGLE_NAMES = ("yaw", "pitch", "roll")


class PeerError(RuntimeError):
    """A peer that cannot be loaded or run (missing file, missing onnxruntime, bad spec)."""


# --------------------------------------------------------------------------------------------- spec


@dataclasses.dataclass(frozen=True)
class CropRule:
    """Which square-or-not region of the full image a model sees.

    ``source="landmarks"``: bounding box of the landmarks that are present (> 0 in x and y), falling
    back to the face box when a sample has none; ``source="box"``: the face box. The base box is then
    widened by ``margins`` = (left, top, right, bottom) as fractions of its width (left/right) or height
    (top/bottom) and clipped to the image, in FSA-Net's integer arithmetic (see :func:`crop_box`).
    """

    source: Literal["landmarks", "box"] = "landmarks"
    margins: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 0.6)


@dataclasses.dataclass(frozen=True)
class PeerSpec:
    """Model files and preprocessing of one published head-pose model.

    Input tensor = ``(pixels / pixel_scale - mean) / std`` per channel, channels in ``channel_order``,
    laid out as ``layout``. The output named ``output_name`` holds three angles in ``angle_order`` and
    ``output_unit``; they are reordered to (yaw, pitch, roll) degrees. Batches: a model whose input has a
    fixed batch dimension is fed that many at a time; otherwise at most ``max_batch`` per run (None: the
    whole batch the caller gives).
    """

    name: str
    files: tuple[str, ...]
    subdir: str
    input_size: tuple[int, int] = (64, 64)  # (height, width)
    channel_order: Literal["RGB", "BGR"] = "BGR"
    pixel_scale: float = 1.0
    mean: tuple[float, float, float] = (127.5, 127.5, 127.5)
    std: tuple[float, float, float] = (128.0, 128.0, 128.0)
    layout: Literal["NCHW", "NHWC"] = "NCHW"
    crop: CropRule = CropRule()
    input_name: str = "input"
    output_name: str = "output"
    angle_order: tuple[str, str, str] = ("yaw", "pitch", "roll")
    output_unit: Literal["degrees", "radians"] = "degrees"
    max_batch: int | None = None
    how_to_get: str = ""
    # Reference figures {"set": ..., "yaw": ..., "pitch": ..., "roll": ...}; not hashed (a dict), so specs stay hashable.
    published_mae: dict | None = dataclasses.field(default=None, hash=False)

    def __post_init__(self):
        if sorted(self.angle_order) != sorted(ANGLE_NAMES):
            raise PeerError(f"peer {self.name!r}: angle_order must be a permutation of {ANGLE_NAMES}, got {self.angle_order}")
        if not self.files:
            raise PeerError(f"peer {self.name!r}: no model files")
        if self.max_batch is not None and self.max_batch < 1:
            raise PeerError(f"peer {self.name!r}: max_batch must be >= 1 or None, got {self.max_batch}")


FSANET = PeerSpec(
    name="fsanet",
    files=("fsanet-1x1-iter-688590.onnx", "fsanet-var-iter-688590.onnx"),
    subdir="fsanet",
    how_to_get=(
        "FSA-Net ONNX exports (MIT licence): the two files of ../shared/models/fsanet/, or export them from "
        "https://github.com/shamangary/FSA-Net (pre-trained 300W-LP models) and put them in "
        "<model dir>/fsanet/; set $HPE_PEER_DIR or pass --model-dir"
    ),
    published_mae={"set": "AFLW2000 (1969)", "yaw": 4.64, "pitch": 6.10, "roll": 4.79},
)

# WHENet (Zhou & Gregson, BMVC 2020), the released full-range model exported to ONNX (models/whenet/README.md):
# RGB, raw 0..255 NHWC (the ImageNet normalisation is inside the graph), dynamic batch; the output is already
# decoded to degrees (yaw over [-180, 180), pitch/roll over [-99, 99)). WHENet has no AFLW2000 crop code of its
# own: FSA-Net's rule (landmark box + 0.6 each side) is used, as the README there says.
WHENET = PeerSpec(
    name="whenet",
    files=("whenet.onnx",),
    subdir="whenet",
    input_size=(224, 224),
    channel_order="RGB",
    pixel_scale=1.0,
    mean=(0.0, 0.0, 0.0),
    std=(1.0, 1.0, 1.0),
    layout="NHWC",
    crop=CropRule(source="landmarks", margins=(0.6, 0.6, 0.6, 0.6)),
    input_name="input_rgb",
    output_name="yaw_pitch_roll",
    angle_order=("yaw", "pitch", "roll"),
    output_unit="degrees",
    max_batch=64,  # EfficientNet-B0 at 224 px: bounded memory per run
    how_to_get=(
        "WHENet ONNX export (BSD-3-Clause): whenet.onnx of ../shared/models/whenet/ (see its README.md for how "
        "it was exported from the authors' WHENet.h5), put in <model dir>/whenet/; set $HPE_PEER_DIR or pass --model-dir"
    ),
    # Non-occluded AFLW2000 row as printed in Celestino et al. (their protocol; FSA-Net's 0.6 margin gives more).
    published_mae={"set": "AFLW2000, as printed in the LSR paper", "yaw": 4.475, "pitch": 6.222, "roll": 5.017},
)

PEERS: dict[str, PeerSpec] = {FSANET.name: FSANET, WHENET.name: WHENET}


def register_peer(spec: PeerSpec) -> None:
    """Add (or replace) a named peer in the registry."""
    PEERS[spec.name] = spec


def get_spec(name_or_spec: str | PeerSpec) -> PeerSpec:
    if isinstance(name_or_spec, PeerSpec):
        return name_or_spec
    if name_or_spec not in PEERS:
        raise PeerError(f"unknown peer {name_or_spec!r}; known peers: {', '.join(sorted(PEERS))}")
    return PEERS[name_or_spec]


# --------------------------------------------------------------------------------------------- crop


def present_landmarks(landmarks) -> np.ndarray:
    """The landmarks with positive x and y (AFLW2000-3D marks missing ones -1 in x or y)."""
    if landmarks is None:
        return np.zeros((0, 2), np.float64)
    lm = np.asarray(landmarks, np.float64).reshape(-1, 2)
    return lm[(lm[:, 0] > 0) & (lm[:, 1] > 0)]


def crop_box(image_shape, face_box, landmarks, rule: CropRule) -> tuple[int, int, int, int]:
    """Integer crop (x0, y0, x1, y1) of the rule on an image of ``image_shape`` (H, W, ...).

    Integer arithmetic as FSA-Net's ``create_db_type1.py`` (the published AFLW2000 protocol): the base
    box is truncated to int, widened by ``int(x - margin * w)`` etc., and clipped to ``[0, W - 1]`` x
    ``[0, H - 1]``; the crop is ``image[y0:y1, x0:x1]``.
    """
    h, w = int(image_shape[0]), int(image_shape[1])
    lm = present_landmarks(landmarks) if rule.source == "landmarks" else np.zeros((0, 2))
    if len(lm):
        bx0, by0 = lm.min(axis=0)
        bx1, by1 = lm.max(axis=0)
    elif face_box is not None:
        bx0, by0, bx1, by1 = (float(v) for v in np.asarray(face_box, np.float64).reshape(4))
    else:
        raise ValueError("crop needs a face box or landmarks, got neither")
    bx0, by0, bx1, by1 = int(bx0), int(by0), int(bx1), int(by1)
    bw, bh = bx1 - bx0, by1 - by0
    left, top, right, bottom = rule.margins
    x0 = max(int(bx0 - left * bw), 0)
    y0 = max(int(by0 - top * bh), 0)
    x1 = min(int(bx1 + right * bw), w - 1)
    y1 = min(int(by1 + bottom * bh), h - 1)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"empty crop {(x0, y0, x1, y1)} from box {(bx0, by0, bx1, by1)} on a {w}x{h} image")
    return x0, y0, x1, y1


def crop_for_peer(image: np.ndarray, face_box, landmarks, spec: PeerSpec) -> np.ndarray:
    """The model's view of one face: crop by ``spec.crop``, resized to ``spec.input_size``, uint8 RGB."""
    x0, y0, x1, y1 = crop_box(image.shape, face_box, landmarks, spec.crop)
    out_h, out_w = spec.input_size
    return cv2.resize(image[y0:y1, x0:x1], (out_w, out_h), interpolation=cv2.INTER_LINEAR)


def to_input_tensor(crops_rgb: Sequence[np.ndarray], spec: PeerSpec) -> np.ndarray:
    """Stack RGB uint8 crops into the model's float32 input (channel order, normalisation, layout)."""
    x = np.stack([np.asarray(c) for c in crops_rgb]).astype(np.float32)  # N, H, W, 3 (RGB)
    if spec.channel_order == "BGR":
        x = x[..., ::-1]
    x = (x / np.float32(spec.pixel_scale) - np.asarray(spec.mean, np.float32)) / np.asarray(spec.std, np.float32)
    if spec.layout == "NCHW":
        x = x.transpose(0, 3, 1, 2)
    return np.ascontiguousarray(x, np.float32)


def to_yaw_pitch_roll(raw: np.ndarray, spec: PeerSpec) -> np.ndarray:
    """Model outputs [N, 3] in the spec's order/unit -> (yaw, pitch, roll) degrees."""
    raw = np.asarray(raw, np.float64).reshape(-1, 3)
    out = raw[:, [spec.angle_order.index(a) for a in ANGLE_NAMES]]
    return np.degrees(out) if spec.output_unit == "radians" else out


# --------------------------------------------------------------------------------------------- runner


def resolve_model_dir(model_dir=None) -> Path:
    """Explicit ``model_dir``, else ``$HPE_PEER_DIR``, else ``shared_dir()/models``."""
    if model_dir is not None:
        return Path(model_dir)
    env = os.environ.get("HPE_PEER_DIR")
    if env:
        return Path(env)
    shared = shared_dir()
    if shared is None:
        raise PeerError("no model dir: pass model_dir / --model-dir, set $HPE_PEER_DIR, or provide ../shared/models")
    return shared / "models"


def model_paths(spec: PeerSpec, model_dir=None) -> list[Path]:
    """Paths of the spec's files: ``<dir>/<subdir>/<file>``, or ``<dir>/<file>`` when the dir is the peer's own."""
    root = resolve_model_dir(model_dir)
    paths = []
    for f in spec.files:
        candidates = [root / spec.subdir / f, root / f]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise PeerError(
                f"peer {spec.name!r}: model file {f!r} not found (looked for {candidates[0]} and {candidates[1]}). "
                f"How to get it: {spec.how_to_get or 'see the peer documentation'}"
            )
        paths.append(found)
    return paths


def _import_onnxruntime():
    try:
        import onnxruntime
    except ImportError as e:
        raise PeerError(
            "running peer models needs onnxruntime, which is an optional extra: pip install 'hpe_jax[peers]' "
            "(or pip install onnxruntime)"
        ) from e
    return onnxruntime


class Peer:
    """A loaded peer: one ONNX session per file; outputs averaged over the ensemble."""

    def __init__(self, spec: PeerSpec, paths: Sequence[Path], threads: int | None = None):
        ort = _import_onnxruntime()
        self.spec = spec
        self.paths = list(paths)
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        self.sessions = []
        for p in self.paths:
            try:
                self.sessions.append(ort.InferenceSession(str(p), sess_options=opts, providers=["CPUExecutionProvider"]))
            except Exception as e:  # onnxruntime raises its own Fail/InvalidGraph types
                raise PeerError(f"{p}: not a loadable ONNX model ({type(e).__name__}: {e})") from e
        # The FSA-Net exports fix the batch dim at 1; a fixed dim means we loop (the API stays batched).
        self.chunk = [self._fixed_batch(s) or spec.max_batch for s in self.sessions]

    @property
    def name(self) -> str:
        return self.spec.name

    def _fixed_batch(self, session) -> int | None:
        inputs = {i.name: i for i in session.get_inputs()}
        if self.spec.input_name not in inputs:
            raise PeerError(f"peer {self.spec.name!r}: model has no input {self.spec.input_name!r} (has {sorted(inputs)})")
        dim = inputs[self.spec.input_name].shape[0]
        return dim if isinstance(dim, int) else None

    def _run(self, k: int, x: np.ndarray) -> np.ndarray:
        session, step = self.sessions[k], self.chunk[k] or len(x)
        outputs = {o.name for o in session.get_outputs()}
        if self.spec.output_name not in outputs:
            raise PeerError(f"peer {self.spec.name!r}: model has no output {self.spec.output_name!r} (has {sorted(outputs)})")
        feed = self.spec.input_name
        chunks = [session.run([self.spec.output_name], {feed: x[i : i + step]})[0] for i in range(0, len(x), step)]
        return np.concatenate(chunks, axis=0)

    def predict_crops(self, crops_rgb: Sequence[np.ndarray], *, each: bool = False) -> np.ndarray:
        """Angles of already-cropped RGB faces: ``[N, 3]`` degrees, or ``[n_models, N, 3]`` with ``each``."""
        if len(crops_rgb) == 0:
            return np.zeros((len(self.sessions), 0, 3) if each else (0, 3), np.float64)
        x = to_input_tensor(crops_rgb, self.spec)
        per_model = np.stack([to_yaw_pitch_roll(self._run(k, x), self.spec) for k in range(len(self.sessions))])
        return per_model if each else per_model.mean(axis=0)

    def crops(self, images_rgb, boxes=None, landmarks=None) -> list[np.ndarray]:
        n = len(images_rgb)
        if boxes is not None and len(boxes) != n:
            raise ValueError(f"{n} images but {len(boxes)} boxes")
        if landmarks is not None and len(landmarks) != n:
            raise ValueError(f"{n} images but {len(landmarks)} landmark sets")
        return [
            crop_for_peer(
                images_rgb[i],
                None if boxes is None else boxes[i],
                None if landmarks is None else landmarks[i],
                self.spec,
            )
            for i in range(n)
        ]

    def predict(self, images_rgb: Sequence[np.ndarray], boxes=None, landmarks=None, *, each: bool = False) -> np.ndarray:
        """(yaw, pitch, roll) degrees ``[N, 3]`` of one face per full RGB image, cropped by the spec."""
        return self.predict_crops(self.crops(images_rgb, boxes, landmarks), each=each)


def load_peer(name_or_spec: str | PeerSpec, model_dir=None, threads: int | None = None) -> Peer:
    """Load a registered peer (or a spec) with its files from the resolved model dir."""
    spec = get_spec(name_or_spec)
    paths = model_paths(spec, model_dir)  # raises naming the missing file before onnxruntime is needed
    return Peer(spec, paths, threads=threads)


# --------------------------------------------------------------------------------------------- data


def iter_folder_records(dataset_dir) -> Iterator[dict]:
    """AFLW2000-style ``imageNNNNN.jpg`` + ``.mat`` pairs as records (id, image RGB, angles, face_box, landmarks).

    The folder is checked now (a clear error before any model is run); the pairs are read lazily.
    """
    d = Path(dataset_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: dataset folder not found")
    mats = sorted(d.glob("*.mat"))
    if not mats:
        raise FileNotFoundError(f"{d}: no .mat label files")
    return _folder_records(mats)


def images_without_labels(dataset_dir) -> list[Path]:
    """The ``.jpg`` files of an AFLW2000-style folder that have no ``.mat`` (the evaluation skips them)."""
    return sorted(j for j in Path(dataset_dir).glob("*.jpg") if not j.with_suffix(".mat").is_file())


def _folder_records(mats: list[Path]) -> Iterator[dict]:
    for mat in mats:
        jpg = mat.with_suffix(".jpg")
        if not jpg.is_file():
            raise FileNotFoundError(f"{jpg}: image missing for label file {mat.name}")
        labels = read_pose_mat(mat)
        yield {
            "id": mat.stem,
            "image": read_image(jpg),
            "angles": labels["angles"],
            "face_box": landmark_box(labels["landmarks"]),
            "landmarks": labels["landmarks"],
        }


def iter_tfds_records(dataset: str, data_dir=None, split: str = "test") -> Iterator[dict]:
    """Records of a TFDS dataset in the shared feature layout (``hpe_jax/data/features.py``).

    The dataset is opened now, built on first use like the training pipeline's (``open_source``: from
    ``$HPE_MANUAL_DIR`` for the real sets); examples are decoded lazily.
    """
    source = open_source(f"{dataset}:{split}", data_dir)
    return _tfds_records(source, dataset)


def _text(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _tfds_records(source, dataset: str) -> Iterator[dict]:
    for i in range(len(source)):
        ex = source[i]
        ident = _text(ex["id"])
        yield {
            "id": ident,
            "image": decode_image(ex["image"], f"{dataset}[{ident}]"),
            "angles": np.array([ex["yaw"], ex["pitch"], ex["roll"]], np.float64),
            "face_box": np.asarray(ex["face_box"], np.float64),
            "landmarks": np.asarray(ex["landmarks"], np.float64),
        }


# --------------------------------------------------------------------------------------------- evaluation


@dataclasses.dataclass
class EvalResult:
    ids: list[str]
    per_model: np.ndarray  # [n_models, n_kept, 3] degrees, one row per ensemble member
    labels: np.ndarray  # [n_kept, 3] degrees
    dropped: int  # samples with a label outside [-99, 99) (predictions are never filtered)
    seconds: float

    @property
    def predictions(self) -> np.ndarray:
        """The ensemble's prediction: mean over members, [n_kept, 3] degrees."""
        return self.per_model.mean(axis=0)

    @property
    def kept(self) -> int:
        return len(self.ids)


ROW_KEYS = ("yaw", "pitch", "roll", "mean", "geodesic_mean", "geodesic_median", "count")


def mae_row(predictions, labels) -> dict:
    """MAE per angle, their ``mean``, the geodesic mean / median (degrees) and ``count``, via
    :func:`hpe_jax.evaluate.mae_metrics` (the same code that scores our models; it re-applies the
    in-range label filter, a no-op on kept samples)."""
    m = mae_metrics(predictions, labels)
    return {k: m[k] for k in ROW_KEYS}


def evaluate_records(peer: Peer, records: Iterable[dict], batch_size: int = 64) -> EvalResult:
    """Predict the in-range records (standard filter: every |angle| < 99) in batches."""
    t0 = time.perf_counter()
    ids, preds, labels, batch = [], [], [], []
    dropped = 0

    def flush():
        if batch:
            images, boxes, lms = ([r[k] for r in batch] for k in ("image", "face_box", "landmarks"))
            preds.append(peer.predict(images, boxes, lms, each=True))
            batch.clear()

    for r in records:
        if not in_range_mask(r["angles"]):
            dropped += 1
            continue
        ids.append(r["id"])
        labels.append(r["angles"])
        batch.append(r)
        if len(batch) >= batch_size:
            flush()
    flush()
    return EvalResult(
        ids=ids,
        per_model=np.concatenate(preds, axis=1) if preds else np.zeros((len(peer.sessions), 0, 3)),
        labels=np.asarray(labels, np.float64).reshape(-1, 3),
        dropped=dropped,
        seconds=time.perf_counter() - t0,
    )


TABLE_COLUMNS = ("model", "set") + ROW_KEYS
TABLE_TITLES = ("model", "set", "yaw", "pitch", "roll", "mean", "geodesic mean", "geodesic median", "count")
TABLE_HEADER = "| " + " | ".join(TABLE_TITLES) + " |"


def markdown_table(rows: Sequence[dict]) -> str:
    """:data:`TABLE_HEADER` rows (errors in degrees, 2 decimals) of :func:`mae_row` dicts plus model and
    set, written by :func:`hpe_jax.results.markdown_table`."""
    cells = [{**r, **{k: float(r[k]) for k in ROW_KEYS[:-1]}, "count": int(r["count"])} for r in rows]
    return results.markdown_table(cells, TABLE_COLUMNS, 2, header=TABLE_TITLES).rstrip("\n")


# --------------------------------------------------------------------------------------------- CLI


def _parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m hpe_jax.peers", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list registered peers")
    ev = sub.add_parser("evaluate", help="MAE of a peer on a dataset (standard |angle| < 99 filter)")
    ev.add_argument("--peer", default="fsanet", help=f"registered peer ({', '.join(sorted(PEERS))})")
    src = ev.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", help="TFDS dataset builder/config, e.g. aflw2000_3d/clean (built on first use)")
    src.add_argument("--dataset-dir", help="raw folder of AFLW2000-style imageNNNNN.jpg + .mat pairs")
    ev.add_argument("--data-dir", help="TFDS data dir (default $HPE_DATA_DIR or workdir/tfds)")
    ev.add_argument("--split", default="test")
    ev.add_argument("--model-dir", help="peer model dir (default $HPE_PEER_DIR or ../shared/models)")
    ev.add_argument("--batch-size", type=int, default=64)
    ev.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    ev.add_argument("--predictions", help="write per-sample predictions as JSON lines here")
    ev.add_argument("--each", action="store_true", help="also report each ensemble member")
    return p.parse_args(argv)


def _write_predictions(path, result: EvalResult) -> None:
    """Per-sample predictions and labels as JSON lines, written whole (:func:`hpe_jax.fsutil.atomic_write_text`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for i, ident in enumerate(result.ids):
        rec = {"id": ident}
        rec.update({a: float(result.predictions[i, k]) for k, a in enumerate(ANGLE_NAMES)})
        rec.update({f"label_{a}": float(result.labels[i, k]) for k, a in enumerate(ANGLE_NAMES)})
        lines.append(json.dumps(rec) + "\n")
    atomic_write_text(path, "".join(lines))


def _evaluate_cli(args) -> int:
    if args.dataset_dir:
        records, set_name = iter_folder_records(args.dataset_dir), Path(args.dataset_dir).name
        unlabelled = images_without_labels(args.dataset_dir)
        if unlabelled:
            print(f"skipped {len(unlabelled)} image(s) without a .mat label file, e.g. {unlabelled[0].name}",
                  file=sys.stderr)
    else:
        records, set_name = iter_tfds_records(args.dataset, args.data_dir, args.split), f"{args.dataset}:{args.split}"
    peer = load_peer(args.peer, args.model_dir, threads=args.threads)
    result = evaluate_records(peer, records, batch_size=args.batch_size)
    if result.kept == 0:
        print(f"no in-range samples in {set_name} ({result.dropped} dropped)", file=sys.stderr)
        return 1
    rows = [{"model": peer.spec.name, "set": set_name, **mae_row(result.predictions, result.labels)}]
    if args.each and len(peer.paths) > 1:
        for path, member in zip(peer.paths, result.per_model):
            rows.append({"model": f"{peer.spec.name}:{path.stem}", "set": set_name, **mae_row(member, result.labels)})
    print(markdown_table(rows))
    print(f"\nkept {result.kept}, dropped {result.dropped} (a label outside [-99, 99); predictions are not filtered); "
          f"{result.kept / max(result.seconds, 1e-9):.1f} samples/s")
    if peer.spec.published_mae:
        pm = peer.spec.published_mae
        mean = np.mean([pm[a] for a in ANGLE_NAMES])
        print(f"published ({pm['set']}): yaw {pm['yaw']:g}, pitch {pm['pitch']:g}, roll {pm['roll']:g}, mean {mean:.3f}")
    if args.predictions:
        _write_predictions(args.predictions, result)
    return 0


def main(argv=None) -> int:
    args = _parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.command == "list":
            for name, spec in sorted(PEERS.items()):
                print(f"{name}: {len(spec.files)} file(s) in <model dir>/{spec.subdir}/, input {spec.input_size} {spec.channel_order}")
            return 0
        return _evaluate_cli(args)
    except (PeerError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
