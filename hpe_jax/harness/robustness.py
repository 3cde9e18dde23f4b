"""Robustness harness: any list of head-pose models on clean, occluded and spoon levels 1-6 of a dataset.
One module (~530 lines) on purpose: the study, its cache and its tables share one result record.

A *model* is one of our exports (evaluated on its own evaluation crop, :func:`hpe_jax.data.crops.eval_crop`
with the export's ``image_size`` / ``eval_k``) or a peer (:mod:`hpe_jax.harness.peers`: a shipped one by name or
any ONNX model by its spec file, with its own crop rule from the landmarks or the face box). Every model sees
the very same occluded images: the builders
paste the occluder on the FULL image at build time (``data_builders/synthetic_heads`` and
:func:`data_builders.common.finish_example` -> :func:`data_builders.common.occlude`), with the occluder,
scale, centre and angle drawn from ``(example id, seed)`` relative to the face box, before any crop. So
each model's own crop cuts the same occluded face out of the same pixels.

Each (model, set) result is a JSON-ready dict (MAE per angle and mean, geodesic mean / median, the mean
``occluded_fraction`` of the kept examples and, for our exports, the bin uncertainty of
:mod:`hpe_jax.evaluation.uncertainty`) and is cached under ``<out>/cache/`` keyed by the model's fingerprint (peer:
its spec), the set and ``max_examples``: adding one model to a study evaluates only that model.
The command line is ``python -m experiments.robustness``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from hpe_jax.builds.datasets import open_source
from hpe_jax.core.fsutil import atomic_write
from hpe_jax.data.images import decode_image
from hpe_jax.data.occluder_source import library_dir, library_identity, pastes_on_real_faces
from hpe_jax.data.official import label_filter_of
from hpe_jax.data.pipeline import as_str
from hpe_jax.data.refs import DatasetRef
from hpe_jax.evaluation import uncertainty as unc_lib
from hpe_jax.evaluation.evaluate import predict_samples
from hpe_jax.evaluation.inference import (
    ExportPredictor,
    ExportRunner,
    export_label,
    face_boxes,
    has_uncertainty,
    note_if_synthetic_on_real,
    spec_meta,
)
from hpe_jax.evaluation.metrics import ANGLE_NAMES, METRIC_KEYS, NonFiniteError, mae_metrics
from hpe_jax.evaluation.uncertainty import BinUncertainty
from hpe_jax.harness.peers import PeerError, crop_landmarks, load_peer, model_paths, resolve_peer
from hpe_jax.nn.checkpoint import fingerprint, read_model_meta

CACHE_VERSION = 1
NUM_LEVELS = 6
# Columns of a robustness table: (config name without suffix, column label).
COLUMNS = (("clean", "clean"), ("occluded", "occluded")) + tuple(
    (f"spoon_level_{k}", f"L{k}") for k in range(1, NUM_LEVELS + 1)
)


class RobustnessError(ValueError):
    """A model, peer or dataset that cannot be used (the message names it)."""


# --------------------------------------------------------------------------------------------- sets


def set_specs(dataset: str, split: str = "test", suffix: str = "", family: str = "") -> list[tuple[str, str]]:
    """``[(column label, "builder/config<suffix>:split")]`` for clean, occluded and spoon levels 1-6.

    ``suffix`` selects a config family, e.g. ``"_smoke"`` for ``synthetic_heads/clean_smoke``; ``family``
    a family of pre-occluded sets (``"official"``: ``official``, ``official_occluded``,
    ``official_spoon_level_<k>``, :mod:`hpe_jax.data.official`).
    """
    if not dataset or "/" in dataset or ":" in dataset:
        raise RobustnessError(f"dataset {dataset!r}: give a builder name such as synthetic_heads or aflw2000_3d")
    if family:
        names = {"clean": family, "occluded": f"{family}_occluded"}
        return [(label, f"{dataset}/{names.get(c, f'{family}_{c}')}:{split}") for c, label in COLUMNS]
    return [(label, f"{dataset}/{config}{suffix}:{split}") for config, label in COLUMNS]


def matching_suffix(models: Sequence[ModelRef], dataset: str) -> str:
    """The config suffix of ``dataset`` the exports among ``models`` were evaluated on (``"_smoke"`` for
    a smoke run's checkpoints, so they meet the sets they were trained and tested on); ``""`` when no export
    names one, or they disagree."""
    found = set()
    for m in models:
        if m.kind != "export":
            continue
        for spec in (read_model_meta(m.target).get("config") or {}).get("eval_sets") or ():
            ref = DatasetRef.parse(spec)
            if ref.builder == dataset and ref.kind in ("clean", "occluded"):
                found.add(ref.suffix)
    return found.pop() if len(found) == 1 else ""


@dataclasses.dataclass
class Sample:
    """One decoded example: full RGB image, labels and what the crops need."""

    id: str
    image: np.ndarray
    angles: np.ndarray  # (yaw, pitch, roll) degrees
    face_box: np.ndarray
    landmarks: np.ndarray
    occluded_fraction: float
    landmarks_68: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))


def iter_samples(source, max_examples: int | None = None) -> Iterator[Sample]:
    """Decoded examples of a source (the first ``max_examples``), read lazily."""
    n = len(source) if max_examples is None else min(int(max_examples), len(source))
    for i in range(n):
        rec = source[i]
        ident = as_str(rec["id"])
        yield Sample(
            id=ident,
            image=decode_image(rec["image"], f"{source.name} example {ident!r}"),
            angles=np.array([rec["yaw"], rec["pitch"], rec["roll"]], np.float64),
            face_box=np.asarray(rec["face_box"], np.float64),
            landmarks=np.asarray(rec["landmarks"], np.float64).reshape(-1, 2),
            occluded_fraction=float(rec["occluded_fraction"]),
            landmarks_68=np.asarray(rec.get("landmarks_68", np.zeros((0, 2))), np.float64).reshape(-1, 2),
        )


def batches(samples: Iterator[Sample], size: int) -> Iterator[list[Sample]]:
    batch = []
    for s in samples:
        batch.append(s)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


# --------------------------------------------------------------------------------------------- models


def export_runner(export_dir) -> ExportRunner:
    """Our export behind the one jitted forward of :mod:`hpe_jax.evaluation.inference` (exports of one architecture
    share one compilation; batches are padded to one shape). Its logits give the bin uncertainty."""
    try:
        return ExportRunner(export_dir)
    except (ValueError, OSError, KeyError) as e:  # CheckpointError, unreadable files
        raise RobustnessError(f"--checkpoint {export_dir}: {e}") from None


@dataclasses.dataclass(frozen=True)
class ModelRef:
    """A model of a study: ``kind`` "export" (``target`` = export dir) or "peer" (``target`` = peer name
    or spec file)."""

    name: str
    kind: str
    target: str

    @property
    def is_export(self) -> bool:
        return self.kind == "export"


def parse_checkpoint(arg: str) -> ModelRef:
    """``PATH`` or ``NAME=PATH`` -> an export :class:`ModelRef` (checked: it must be an export)."""
    name, sep, path = arg.partition("=")
    if not sep:
        name, path = "", arg
    if sep and not name:
        raise RobustnessError(f"--checkpoint {arg!r}: empty name before '='")
    try:
        meta = read_model_meta(path)
    except ValueError as e:  # CheckpointError: no model_meta.json
        raise RobustnessError(f"--checkpoint {path}: {e}") from None
    return ModelRef(name or export_label(Path(path).absolute(), meta), "export", str(Path(path)))


def parse_peers(arg: str | None) -> list[ModelRef]:
    """``"fsanet,whenet,my_model.toml"`` -> peer :class:`ModelRef` s named by their specs (unknown names raise
    naming the known ones; a malformed spec file raises naming the field)."""
    out = []
    for target in (n.strip() for n in (arg or "").split(",")):
        if target:
            try:
                spec = resolve_peer(target)
            except PeerError as e:
                raise RobustnessError(str(e)) from None
            out.append(ModelRef(spec.name, "peer", target))
    return out


def model_meta(model: ModelRef) -> dict:
    """What is known of how a model was trained: an export's metadata, or its peer spec's ``trained_on``."""
    if model.is_export:
        return read_model_meta(model.target)
    spec = resolve_peer(model.target)
    return spec_meta(spec.trained_on, spec.input_size[0])


def unique_names(models: Sequence[ModelRef]) -> list[ModelRef]:
    """Models with distinct names (a repeated name gets ``-2``, ``-3``...)."""
    seen: dict[str, int] = {}
    out = []
    for m in models:
        seen[m.name] = seen.get(m.name, 0) + 1
        out.append(m if seen[m.name] == 1 else dataclasses.replace(m, name=f"{m.name}-{seen[m.name]}"))
    return out


def model_key(model: ModelRef, peer_dir=None) -> str:
    """What identifies a model's predictions: the export's file fingerprint, or the peer's spec and the
    sha256 of its model files (a user's ONNX re-exported under the same name is a new model)."""
    if model.is_export:
        return "export:" + fingerprint(model.target)
    try:
        spec = resolve_peer(model.target)
        digests = [hashlib.sha256(p.read_bytes()).hexdigest()[:16] for p in model_paths(spec, peer_dir)]
    except PeerError as e:
        raise RobustnessError(str(e)) from None
    return "peer:" + repr(spec) + ":" + ",".join(digests)


# --------------------------------------------------------------------------------------------- evaluation


def _scored(model: ModelRef, set_spec: str, pred, true) -> dict:
    try:
        return mae_metrics(pred, true, label_filter=label_filter_of(set_spec))
    except NonFiniteError as e:
        raise RobustnessError(f"{model.name} on {set_spec}: {e}") from None


def _result(model: ModelRef, set_spec: str, ids, pred, true, frac, dropped: int, seconds: float, unc=None) -> dict:
    if not ids:
        raise RobustnessError(f"{set_spec}: no example with all labels in range for {model.name}")
    out = {
        "model": model.name,
        "kind": model.kind,
        "set": set_spec,
        "ids": list(ids),
        "metrics": {k: v for k, v in _scored(model, set_spec, pred, true).items() if k in METRIC_KEYS},
        "occluded_fraction": float(np.mean(frac)),
        "seconds": float(seconds),
    }
    out["metrics"]["dropped"] = int(dropped)
    if unc is not None:
        out["uncertainty"] = uncertainty_summary(unc, true)
    return out


def uncertainty_summary(unc: unc_lib.BinUncertainty, true) -> dict:
    """Mean std / entropy per angle and overall, the Spearman correlations (std vs absolute error) and the
    reliability table (deciles of the three-angle mean std against the mean absolute error)."""
    true = np.asarray(true, np.float64).reshape(-1, 3)
    err = np.abs(unc.angles - true).mean(axis=1)
    names = ANGLE_NAMES
    return {
        "std_mean": float(unc.std.mean()),
        "entropy_mean": float(unc.entropy.mean()),
        "std": {a: float(unc.std[:, k].mean()) for k, a in enumerate(names)},
        "spearman": unc_lib.spearman_per_angle(unc, true, "std"),
        "spearman_entropy": unc_lib.spearman_per_angle(unc, true, "entropy")["mean"],
        "reliability": unc_lib.reliability_table(unc.score("std"), err),
    }


class Evaluator:
    """Loads each model once (lazily) and evaluates it on sets, streaming batches of decoded examples."""

    def __init__(self, data_dir=None, *, batch_size: int = 32, peer_dir=None, threads: int | None = None):
        self.data_dir, self.batch_size, self.peer_dir, self.threads = data_dir, int(batch_size), peer_dir, threads
        self._loaded: dict[str, object] = {}

    def _load(self, model: ModelRef):
        if model.name not in self._loaded:
            if model.is_export:
                self._loaded[model.name] = ExportPredictor(export_runner(model.target), batch_size=self.batch_size)
            else:
                try:
                    self._loaded[model.name] = load_peer(model.target, self.peer_dir, threads=self.threads)
                except PeerError as e:
                    raise RobustnessError(str(e)) from None
        return self._loaded[model.name]

    def evaluate(self, model: ModelRef, source, set_spec: str, max_examples: int | None = None) -> dict:
        """The result dict of ``model`` on ``source`` (labels outside [-99, 99) dropped, as everywhere)."""
        predictor = self._load(model)
        with_unc = model.is_export and has_uncertainty(predictor)
        if model.is_export:  # the angles and (bin heads) their uncertainty, in one batch shape (one compilation)

            def predict(kept):
                images, boxes = [s.image for s in kept], face_boxes(predictor, kept)
                return (
                    predictor.predict_with_uncertainty(images, boxes) if with_unc else predictor.predict(images, boxes)
                )
        else:

            def predict(kept):
                marks = [crop_landmarks(predictor.spec, s, f"{set_spec} example {s.id!r}") for s in kept]
                return predictor.predict([s.image for s in kept], face_boxes(predictor, kept), marks)

        try:
            got = predict_samples(
                predict,
                iter_samples(source, max_examples),
                self.batch_size,
                extra="occluded_fraction",
                label_filter=label_filter_of(set_spec),  # the set's (an official spoon level's is one-sided)
            )
        except NonFiniteError as e:  # a broken model's outputs, seen while predicting
            raise RobustnessError(f"{model.name} on {set_spec}: {e}") from None
        unc = None
        if with_unc and got.outputs:
            unc = BinUncertainty.concat(got.outputs)
            pred_arr = unc.angles
        else:
            pred_arr = np.concatenate(got.outputs) if got.outputs else np.zeros((0, 3))
        ids, true_arr, frac, dropped = got.ids, got.labels, got.extra, got.dropped
        t0 = time.perf_counter() - got.seconds
        return _result(model, set_spec, ids, pred_arr, true_arr, frac, dropped, time.perf_counter() - t0, unc)


# --------------------------------------------------------------------------------------------- cache


def cache_key(model_id: str, set_spec: str, max_examples: int | None) -> str:
    text = json.dumps(
        {"v": CACHE_VERSION, "model": model_id, "set": set_spec, "max_examples": max_examples}, sort_keys=True
    )
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "model"


class ResultCache:
    """One JSON per (model, set, max_examples) under ``root``, written atomically."""

    def __init__(self, root):
        self.root = Path(root)

    def path(self, model: ModelRef, key: str) -> Path:
        return self.root / f"{_slug(model.name)}-{key}.json"

    def get(self, model: ModelRef, key: str, set_spec: str) -> dict | None:
        """The cached result of ``model`` on ``set_spec`` under ``key``, or None (recomputed) for an entry that is
        missing, unreadable, not a result, or another model's or set's (copied in by hand)."""
        p = self.path(model, key)
        if not p.is_file():
            return None
        try:
            entry = json.loads(p.read_bytes().decode("utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return None
        if entry_problem(entry, model, key, set_spec) is not None:
            return None
        return {k: v for k, v in entry.items() if k != "key"}  # the result as evaluate gave it

    def put(self, model: ModelRef, key: str, result: dict) -> None:
        p = self.path(model, key)
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(p, json.dumps({**result, "key": key}, indent=1))


def entry_problem(entry, model: ModelRef, key: str, set_spec: str) -> str | None:
    """Why a cache entry is not the result of ``model`` on ``set_spec`` under ``key`` (None when it is)."""
    if not isinstance(entry, dict):
        return f"not a JSON object (a {type(entry).__name__})"
    for field, want in (("key", key), ("model", model.name), ("set", set_spec)):
        if entry.get(field) != want:
            return f"its {field} is {entry.get(field)!r}, not {want!r}"
    metrics = entry.get("metrics")
    if not isinstance(metrics, dict):
        return "no metrics"
    for k in ("yaw", "pitch", "roll", "mean", "count"):
        v = metrics.get(k)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
            return f"metrics.{k} is {v!r}"
    return None


@dataclasses.dataclass
class Study:
    """Every model on every set of one dataset: ``results[model][column]`` plus cache statistics."""

    dataset: str
    sets: list[tuple[str, str]]  # (column label, set spec)
    models: list[ModelRef]
    results: dict[str, dict[str, dict]]
    cache_hits: int = 0
    evaluated: int = 0
    occluder_library: dict | None = None  # what its pasted sets pasted (library_identity); None: none pasted


def open_set(set_spec: str, data_dir=None, manual_dir=None, max_examples: int | None = None, occluder_library=None):
    """``open_source`` with the pipeline's DataError turned into one :class:`RobustnessError`; an unbuilt
    synthetic set is read as its first ``max_examples`` only, not built whole."""
    kwargs = dict(manual_dir=manual_dir, max_examples=max_examples, build_all=False, occluder_library=occluder_library)
    try:
        return open_source(DatasetRef.parse(set_spec), data_dir, **kwargs)
    except ValueError as e:  # DataError (not built, no manual dir, no split), builder ValueErrors
        raise RobustnessError(str(e).strip().splitlines()[0]) from None  # one line: the instructions follow it


class Progress:
    """One line per evaluation of a study: how far it is, and the time left at the pace so far."""

    def __init__(self, total: int, log: Callable[[str], None]):
        self.total, self.log, self.count, self.timed, self.seconds, self._t0 = total, log, 0, 0, 0.0, 0.0

    def skip(self) -> None:
        self.count += 1

    def start(self, what: str) -> None:
        self.count += 1
        left = self.total - self.count + 1
        eta = f", ~{left * self.seconds / self.timed:.0f} s left" if self.timed else ""
        self.log(f"[{self.count}/{self.total}] {what} ...{eta}")
        self._t0 = time.perf_counter()

    def done(self) -> None:
        self.timed += 1
        self.seconds += time.perf_counter() - self._t0


def set_key(spec: str, tag: str | None, occluder_library: str | None) -> str:
    """What identifies a set's content in the cache: its spec, ``@tag`` (a folder's sets, or their source
    fingerprint) and, where it pastes occluders on real faces, the library (another library, another set)."""
    key = spec if tag is None else f"{spec}@{tag}"
    if pastes_on_real_faces(spec):
        key += "#" + json.dumps(library_identity(library_dir(occluder_library)), sort_keys=True)
    return key


def run_study(
    models: Sequence[ModelRef],
    dataset: str,
    *,
    split: str = "test",
    suffix: str = "",
    max_examples: int | None = None,
    data_dir=None,
    out=None,
    evaluator: Evaluator | None = None,
    log: Callable[[str], None] = lambda s: None,
    manual_dir=None,
    family: str = "",
    set_tag: str | None = None,
    occluder_library: str | None = None,
) -> Study:
    """Evaluate ``models`` on the clean / occluded / L1..L6 sets of ``dataset``, reusing cached results
    under ``<out>/cache`` (no cache when ``out`` is None). Sets are opened (and built) only when a model
    needs them. ``family``: :func:`set_specs`; ``set_tag``: what identifies the sets' content in the cache
    keys (a fingerprint of their source files), else their folder; a set that pastes occluders on real
    faces is keyed by ``occluder_library`` too (a dir, or None / ``"synthetic"``)."""
    if not models:
        raise RobustnessError("no model to evaluate: give --checkpoint and/or --peers")
    models = unique_names(models)
    sets = set_specs(dataset, split, suffix, family)
    for m in models:
        note_if_synthetic_on_real(m.name, model_meta(m), [sets[0][1]], real_images=manual_dir is not None, say=log)
    evaluator = evaluator or Evaluator(data_dir)
    cache = ResultCache(Path(out) / "cache") if out is not None else None
    ids = {m.name: model_key(m, evaluator.peer_dir) for m in models}
    study = Study(dataset, sets, list(models), {m.name: {} for m in models})
    if any(pastes_on_real_faces(spec) for _, spec in sets):
        study.occluder_library = library_identity(library_dir(occluder_library))
    progress = Progress(len(sets) * len(models), log)
    for label, spec in sets:
        tag = set_tag or (str(Path(manual_dir).resolve()) if manual_dir is not None else None)
        key_of_set = set_key(spec, tag, occluder_library)
        source = None
        for m in models:
            key = cache_key(ids[m.name], key_of_set, max_examples)
            hit = cache.get(m, key, spec) if cache else None
            if hit is not None:
                study.results[m.name][label] = hit
                study.cache_hits += 1
                progress.skip()
                continue
            if source is None:
                source = open_set(spec, data_dir, manual_dir, max_examples, occluder_library)
            progress.start(f"{m.name} on {spec}")
            res = evaluator.evaluate(m, source, spec, max_examples)
            progress.done()
            res["column"] = label
            if cache:
                cache.put(m, key, res)
            study.results[m.name][label] = res
            study.evaluated += 1
    return study
