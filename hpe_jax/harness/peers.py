"""Published head-pose models ("peers") run on this project's protocol, from their authors' weights.

A peer is a set of ONNX model files plus the preprocessing it was trained with (:class:`PeerSpec`, from
:mod:`hpe_jax.harness.peer_spec`): crop rule relative to the face box or the landmarks, input size and layout,
channel order, normalisation, the outputs and their decoding, and the batch handling. Several files
form an ensemble whose outputs are averaged (FSA-Net's usual protocol). Predictions always come back as
``[N, 3]`` (yaw, pitch, roll) in degrees, AFLW2000-3D ``Pose_Para`` convention, so they are scored by
the same code, on the same filtered samples, as our own models: a sample is dropped when one of its
LABELS is outside [-99, 99); predictions are neither filtered nor clipped nor wrapped (WHENet's yaw
covers [-180, 180): a frontal face predicted at 170 costs its full error; see :mod:`hpe_jax.evaluation.evaluate`).

Details: docs/internals.md, ``hpe_jax.harness.peers``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from hpe_jax.builds.datasets import open_source
from hpe_jax.core.fsutil import atomic_write
from hpe_jax.core.paths import shared_dir
from hpe_jax.data.images import decode_image
from hpe_jax.evaluation import metrics
from hpe_jax.evaluation.evaluate import predict_samples
from hpe_jax.evaluation.inference import face_boxes
from hpe_jax.evaluation.metrics import ANGLE_NAMES, GEODESIC_KEYS, MAE_KEYS, METRIC_TITLES, mae_metrics
from hpe_jax.harness.peer_io import crop_for_peer, decode_outputs, to_input_tensor
from hpe_jax.harness.peer_spec import (
    TDDFA_DECODINGS,
    PeerError,
    PeerSpec,
    PeerSpecError,
    load_spec_file,
    looks_like_spec_path,
    shipped_specs,
)

# --------------------------------------------------------------------------------------------- registry

PEERS: dict[str, PeerSpec] = shipped_specs()
FSANET, WHENET, LIGHTWEIGHT = PEERS["fsanet"], PEERS["whenet"], PEERS["lightweight"]


def resolve_peer(name_or_path: str | os.PathLike | PeerSpec) -> PeerSpec:
    """A registered peer's spec, or the spec in a ``.json`` / ``.toml`` file (validated: a malformed one
    raises :class:`PeerSpecError` naming the file and the field). Files are not opened: see :func:`check_peer`."""
    if isinstance(name_or_path, PeerSpec):
        return name_or_path
    text = str(name_or_path)
    if text in PEERS:
        return PEERS[text]
    if looks_like_spec_path(text) or Path(text).is_file():
        if not Path(text).is_file():
            raise PeerSpecError(f"{text}: peer spec file not found")
        return load_spec_file(text)
    raise PeerError(
        f"unknown peer {text!r}; known peers: {', '.join(sorted(PEERS))} (or give a spec file, "
        f"NAME.json / NAME.toml: see hpe_jax/harness/peer_spec.py)"
    )


get_spec = resolve_peer  # the older name


def check_peer(name_or_spec: str | os.PathLike | PeerSpec, model_dir=None) -> list[Path]:
    """Resolve a peer and check it can run: its files exist, onnxruntime loads each, and each model's
    input and outputs match the spec (name, layout, channels, size, output names and widths). Returns
    the model paths; raises one :class:`PeerError` naming the file and the field."""
    spec = resolve_peer(name_or_spec)
    paths = model_paths(spec, model_dir)
    Peer(spec, paths, threads=1)
    return paths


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
    """Paths of the spec's files: a spec file's are in its folder (``base_dir``); a shipped peer's in
    ``<dir>/<subdir>/<file>``, or ``<dir>/<file>`` when the dir is the peer's own."""
    root = Path(spec.base_dir) if spec.base_dir else resolve_model_dir(model_dir)
    paths = []
    for f in spec.files:
        candidates = [root / f] if spec.base_dir else [root / spec.subdir / f, root / f]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            looked = " and ".join(str(c) for c in dict.fromkeys(candidates))
            raise PeerError(
                f"peer {spec.name!r}: model file {f!r} not found (looked for {looked}). "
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


def _dims(shape) -> list:
    """An ONNX shape with symbolic dims as their names (None when unnamed)."""
    return [d if isinstance(d, int) else (d or None) for d in shape]


def check_session(session, spec: PeerSpec, path) -> int | None:
    """Raise :class:`PeerError` naming ``path`` and the spec field when the model's input or outputs do
    not match ``spec``; returns the model's fixed batch size (None when dynamic)."""
    where = f"peer {spec.name!r}: {path}"
    inputs = {i.name: i for i in session.get_inputs()}
    if spec.input_name not in inputs:
        raise PeerError(
            f"{where}: input.name {spec.input_name!r} is not an input of the model (it has {sorted(inputs)})"
        )
    if len(inputs) > 1:
        raise PeerError(f"{where}: the model has {len(inputs)} inputs {sorted(inputs)}; a peer has one image input")
    info = inputs[spec.input_name]
    if info.type != "tensor(float)":
        raise PeerError(f"{where}: input {spec.input_name!r} is {info.type}; peers feed float32 images")
    shape = _dims(info.shape)
    if len(shape) != 4:
        raise PeerError(f"{where}: input {spec.input_name!r} has shape {shape}; expected 4-d ({spec.layout})")
    channels, hw = (shape[1], shape[2:4]) if spec.layout == "NCHW" else (shape[3], shape[1:3])
    if isinstance(channels, int) and channels != 3:
        raise PeerError(
            f"{where}: input.layout {spec.layout} puts channels on a dim of size {channels} (input shape {shape})"
        )
    for want, got in zip(spec.input_size, hw):
        if isinstance(got, int) and got != want:
            raise PeerError(
                f"{where}: input.size {list(spec.input_size)} does not match the model's input "
                f"shape {shape} ({spec.layout})"
            )
    outputs = {o.name: _dims(o.shape) for o in session.get_outputs()}
    for name in spec.output_names:
        if name not in outputs:
            raise PeerError(f"{where}: output.names: {name!r} is not an output of the model (it has {sorted(outputs)})")
    _check_output_widths(where, spec, outputs)
    return shape[0] if isinstance(shape[0], int) else None


def _check_output_widths(where: str, spec: PeerSpec, outputs: dict) -> None:
    names = spec.output_names
    if spec.decoding in TDDFA_DECODINGS:
        tail = outputs[names[0]][1:]
        if len(tail) != 1 or (isinstance(tail[0], int) and tail[0] < 12):
            raise PeerError(
                f"{where}: output {names[0]!r} has shape {outputs[names[0]]}: decoding {spec.decoding!r} reads "
                "3DDFA's [N, 62] parameters"
            )
        return
    if spec.decoding != "bins":
        want = [3] if len(names) == 1 else [1] * 3
        for name, w in zip(names, want):
            tail = outputs[name][1:]
            width = int(np.prod(tail)) if tail and all(isinstance(d, int) for d in tail) else (1 if not tail else None)
            if width is not None and width != w:
                raise PeerError(
                    f"{where}: output {name!r} has shape {outputs[name]}: with output.names {list(names)} "
                    f"it should hold {w} angle(s) per image"
                )
        return
    counts = dict(zip(ANGLE_NAMES, (b.count for b in spec.bins)))
    for k, name in enumerate(names):
        angle = spec.angle_order[k] if len(names) == 3 else None
        last = outputs[name][-1] if outputs[name] else None
        want = counts[angle] if angle else counts["yaw"]
        if isinstance(last, int) and last != want:
            field = f"output.bins.{angle}.count" if angle else "output.bins.count"
            raise PeerError(f"{where}: {field} is {want} but output {name!r} has shape {outputs[name]}")


def session_options(ort, threads: int | None = None):
    """The peers' onnxruntime options: ``threads`` intra-op threads (default: the cores this process may
    use), one inter-op thread, sequential execution; the graph optimisation stays at onnxruntime's
    ``ORT_ENABLE_ALL`` (basic: 0.48-0.61x, ``benchmarks.peer_sessions``)."""
    opts = ort.SessionOptions()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    opts.intra_op_num_threads = int(threads) if threads else cores
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return opts


class Peer:
    """A loaded peer: one ONNX session per file, each checked against the spec; outputs averaged over
    the ensemble."""

    def __init__(self, spec: PeerSpec, paths: Sequence[Path], threads: int | None = None):
        ort = _import_onnxruntime()
        self.spec = spec
        self.paths = list(paths)
        opts = session_options(ort, threads)
        self.sessions = []
        for p in self.paths:
            try:
                self.sessions.append(
                    ort.InferenceSession(str(p), sess_options=opts, providers=["CPUExecutionProvider"])
                )
            except Exception as e:  # onnxruntime raises its own Fail/InvalidGraph types
                raise PeerError(f"{p}: not a loadable ONNX model ({type(e).__name__}: {e})") from e
        # The FSA-Net exports fix the batch dim at 1; a fixed dim means we loop (the API stays batched).
        self.chunk = [check_session(s, spec, p) or spec.max_batch for s, p in zip(self.sessions, self.paths)]

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def eval_box(self) -> str:
        """``"all_pt2d"`` for a spec that crops around every pt2d entry (a raw folder's ``pt2d_box``)."""
        return "all_pt2d" if self.spec.crop.source == "all_pt2d" else "landmarks"

    def _run(self, k: int, x: np.ndarray) -> np.ndarray:
        """Model ``k`` on ``x`` in chunks, decoded to ``[N, 3]`` degrees. Through IO binding: 1.07-1.45x
        the plain ``run`` on the four shipped peers (``benchmarks.peer_sessions``, docs/performance.md)."""
        session, step = self.sessions[k], self.chunk[k] or len(x)
        names, feed = list(self.spec.output_names), self.spec.input_name
        binding = session.io_binding()
        chunks = []
        for i in range(0, len(x), step):
            binding.bind_cpu_input(feed, np.ascontiguousarray(x[i : i + step]))
            for name in names:
                binding.bind_output(name, "cpu")
            session.run_with_iobinding(binding)
            chunks.append(binding.copy_outputs_to_cpu())
            binding.clear_binding_inputs()
            binding.clear_binding_outputs()
        outputs = [np.concatenate([c[j] for c in chunks], axis=0) for j in range(len(names))]
        return decode_outputs(outputs, self.spec)

    def predict_crops(self, crops_rgb: Sequence[np.ndarray], *, each: bool = False) -> np.ndarray:
        """Angles of already-cropped RGB faces: ``[N, 3]`` degrees, or ``[n_models, N, 3]`` with ``each``."""
        if len(crops_rgb) == 0:
            return np.zeros((len(self.sessions), 0, 3) if each else (0, 3), np.float64)
        x = to_input_tensor(crops_rgb, self.spec)
        per_model = np.stack([self._run(k, x) for k in range(len(self.sessions))])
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

    def predict(
        self, images_rgb: Sequence[np.ndarray], boxes=None, landmarks=None, *, each: bool = False
    ) -> np.ndarray:
        """(yaw, pitch, roll) degrees ``[N, 3]`` of one face per full RGB image, cropped by the spec."""
        return self.predict_crops(self.crops(images_rgb, boxes, landmarks), each=each)


def load_peer(name_or_spec: str | os.PathLike | PeerSpec, model_dir=None, threads: int | None = None) -> Peer:
    """Load a registered peer, a spec file or a spec with its files (checked against the spec)."""
    spec = resolve_peer(name_or_spec)
    paths = model_paths(spec, model_dir)  # raises naming the missing file before onnxruntime is needed
    return Peer(spec, paths, threads=threads)


# --------------------------------------------------------------------------------------------- data


def iter_tfds_records(dataset: str, data_dir=None, split: str = "test", occluder_library=None) -> Iterator[dict]:
    """Records of a TFDS dataset in the shared feature layout (``hpe_jax/data/features.py``).

    The dataset is opened now, built on first use like the training pipeline's (``open_source``: from
    ``$HPE_MANUAL_DIR`` for the real sets, pasting from ``occluder_library``); examples are decoded lazily.
    """
    source = open_source(f"{dataset}:{split}", data_dir, occluder_library=occluder_library)
    return source_records(source, dataset)


def _text(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def source_records(source, dataset: str) -> Iterator[dict]:
    """The examples of a built source as decoded records (id, image RGB, angles, face_box, landmarks)."""
    for i in range(len(source)):
        ex = source[i]
        ident = _text(ex["id"])
        yield {
            "id": ident,
            "image": decode_image(ex["image"], f"{dataset}[{ident}]"),
            "angles": np.array([ex["yaw"], ex["pitch"], ex["roll"]], np.float64),
            "face_box": np.asarray(ex["face_box"], np.float64),
            "landmarks": np.asarray(ex["landmarks"], np.float64),
            "landmarks_68": np.asarray(ex.get("landmarks_68", np.zeros((0, 2))), np.float64).reshape(-1, 2),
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


ROW_KEYS = (*MAE_KEYS, *GEODESIC_KEYS, "count")


def mae_row(predictions, labels) -> dict:
    """MAE per angle, their ``mean``, the geodesic mean / median (degrees) and ``count``, via
    :func:`hpe_jax.evaluation.metrics.mae_metrics` (the same code that scores our models; it re-applies the
    in-range label filter, a no-op on kept samples)."""
    m = mae_metrics(predictions, labels)
    return {k: m[k] for k in ROW_KEYS}


def crop_landmarks(spec: PeerSpec, record, name: str = "") -> np.ndarray:
    """The landmarks a peer's crop rule reads from a record (a dict or an object with the fields): the 68
    fitted points (``crop.source = "pt3d_68"``) or the release's ``landmarks``."""
    get = record.get if isinstance(record, dict) else lambda k, d=None: getattr(record, k, d)
    if spec.crop.source != "pt3d_68":
        return get("landmarks")
    pts = get("landmarks_68")
    if pts is None or len(pts) == 0:
        raise PeerError(
            f'peer {spec.name!r} crops from the 68 fitted points (crop.source = "pt3d_68"), which '
            f"{name or 'this sample'} does not hold: AFLW2000-3D's .mat files have them (aflw2000_3d builds "
            "from version 1.1.0 keep them)"
        )
    return pts


def evaluate_records(peer: Peer, records: Iterable[dict], batch_size: int = 64) -> EvalResult:
    """Predict the in-range records (standard filter: every |angle| < 99) in batches
    (:func:`hpe_jax.evaluation.evaluate.predict_samples`, the loop every model is scored by)."""
    got = predict_samples(
        lambda batch: peer.predict(
            [r["image"] for r in batch],
            face_boxes(peer, batch),
            [crop_landmarks(peer.spec, r, r.get("id", "")) for r in batch],
            each=True,
        ),
        records,
        batch_size,
    )
    per_model = np.concatenate(got.outputs, axis=1) if got.outputs else np.zeros((len(peer.sessions), 0, 3))
    return EvalResult(ids=got.ids, per_model=per_model, labels=got.labels, dropped=got.dropped, seconds=got.seconds)


TABLE_COLUMNS = ("model", "set") + ROW_KEYS
TABLE_TITLES = ("model", "set", *(METRIC_TITLES[k] for k in ROW_KEYS))
TABLE_HEADER = "| " + " | ".join(TABLE_TITLES) + " |"


def peer_table(rows: Sequence[dict], digits: int = 2) -> str:
    """:data:`TABLE_HEADER` rows (errors in degrees, ``digits`` decimals) of :func:`mae_row` dicts plus model
    and set, written by :func:`hpe_jax.evaluation.metrics.markdown_table`."""
    cells = [{**r, **{k: float(r[k]) for k in ROW_KEYS[:-1]}, "count": int(r["count"])} for r in rows]
    return metrics.markdown_table(cells, TABLE_COLUMNS, digits, header=TABLE_TITLES).rstrip("\n")


# --------------------------------------------------------------------------------------------- CLI


def write_predictions(path, result: EvalResult) -> None:
    """Per-sample predictions and labels as JSON lines, written whole
    (:func:`hpe_jax.core.fsutil.atomic_write`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for i, ident in enumerate(result.ids):
        rec = {"id": ident}
        rec.update({a: float(result.predictions[i, k]) for k, a in enumerate(ANGLE_NAMES)})
        rec.update({f"label_{a}": float(result.labels[i, k]) for k, a in enumerate(ANGLE_NAMES)})
        lines.append(json.dumps(rec) + "\n")
    atomic_write(path, "".join(lines))


def with_decoding(spec: PeerSpec, decoding: str | None) -> PeerSpec:
    """``spec`` decoding its outputs another way it can (``--decoding``); one error naming the choices."""
    if decoding is None or decoding == spec.decoding:
        return spec
    if spec.decoding in TDDFA_DECODINGS and decoding in TDDFA_DECODINGS:
        return dataclasses.replace(spec, name=f"{spec.name}:{decoding}", decoding=decoding)
    offers = [d for d in TDDFA_DECODINGS if d != spec.decoding] if spec.decoding in TDDFA_DECODINGS else []
    raise PeerSpecError(
        f"--decoding {decoding}: peer {spec.name!r} decodes {spec.decoding!r}"
        + (f"; it also offers {', '.join(offers)}" if offers else " and offers no other decoding")
    )
