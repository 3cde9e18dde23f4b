"""Checkpoints — the only module that imports orbax.

Two kinds of artefact:

* **Training checkpoints** (:class:`TrainCheckpoints`): the whole train state (params, batch stats,
  optimizer state, step, RNG) plus JSON metadata (config, data position), under ``<dir>/latest``
  (periodic and end-of-epoch saves, the newest ``keep`` kept) and ``<dir>/best`` (the single best by a
  chosen metric). Orbax writes each step to a temporary directory and renames it when complete, so a
  process killed mid-save leaves the previous checkpoint intact.
* **Model exports** (:func:`export_model` / :func:`load_model`): params + batch stats + ``model.json``
  (depth, input size, normalisation, expectation mode, provenance) — what inference, the teacher store,
  peers and student initialisation read.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from hpe_jax.core.fsutil import atomic_directory, is_disk_full
from hpe_jax.core.names import (
    DEPTHS,
    DTYPE_NAMES,
    EXPECTATION_MODES,
    MAX_IMAGE_SIZE,
    NORMALISATIONS,
    NUM_BINS,
    latent_dim_of,
)
from hpe_jax.nn.model import abstract_split

MODEL_META = "model.json"


class CheckpointError(ValueError):
    """A checkpoint or model export that is missing or does not match."""


class DiskFullError(CheckpointError):
    """Not enough free space for a checkpoint or export: checked before writing, so nothing is half-written."""


def tree_nbytes(tree) -> int:
    """Bytes of the arrays in ``tree`` (what a checkpoint of it writes, before its few KB of metadata)."""
    return int(
        sum(
            np.dtype(x.dtype).itemsize * int(np.prod(x.shape))
            for x in jax.tree.leaves(tree)
            if hasattr(x, "shape") and hasattr(x, "dtype")
        )
    )


def check_free_space(directory, needed: int, what: str) -> None:
    """A :class:`DiskFullError` naming ``directory`` and its free space when ``needed`` bytes (plus 5% and
    16 MB of slack for metadata) will not fit."""
    d = Path(directory).absolute()
    while not d.exists() and d != d.parent:
        d = d.parent
    free = shutil.disk_usage(d).free
    want = int(needed * 1.05) + (16 << 20)
    if free < want:
        raise DiskFullError(
            f"{directory}: disk full: {what} needs {want / 1e6:.0f} MB, {free / 1e6:.0f} MB free "
            f"on {d}; free some space (or move the work directory) and rerun to resume"
        )


def _abstract(tree):
    return jax.tree.map(
        lambda x: x if isinstance(x, jax.ShapeDtypeStruct) else ocp.utils.to_shape_dtype_struct(x), tree
    )


class TrainCheckpoints:
    """Periodic + best training checkpoints for exact resume."""

    def __init__(self, directory, *, keep: int = 2, best_metric: str | None = None, best_mode: str = "min"):
        self.directory = Path(directory).absolute()
        self.best_metric = best_metric
        # cleanup_tmp_directories: a save interrupted by a kill leaves a tmp dir; remove it on restart.
        opts = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False, cleanup_tmp_directories=True
        )
        self._latest = ocp.CheckpointManager(self.directory / "latest", options=opts, item_names=("state", "meta"))
        self._best = None
        if best_metric:
            best_opts = ocp.CheckpointManagerOptions(
                max_to_keep=1,
                create=True,
                best_fn=lambda m: m[best_metric],
                best_mode=best_mode,
                enable_async_checkpointing=False,
                cleanup_tmp_directories=True,
            )
            self._best = ocp.CheckpointManager(self.directory / "best", options=best_opts, item_names=("state", "meta"))

    @staticmethod
    def _args(state, meta):
        return ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))

    def save(self, step: int, state, meta: dict) -> None:
        if step in self._latest.all_steps():
            return
        check_free_space(self.directory, tree_nbytes(state), f"the checkpoint of step {step}")
        try:
            self._latest.save(step, args=self._args(state, meta), force=True)
            self._latest.wait_until_finished()
        except Exception as e:  # a disk that filled up meanwhile: one line, not orbax's asyncio traces
            if not is_disk_full(e):
                raise
            for tmp in (self.directory / "latest").glob(f"{step}.orbax-checkpoint-tmp*"):
                shutil.rmtree(tmp, ignore_errors=True)
            raise DiskFullError(
                f"{self.directory}: disk full while writing the checkpoint of step {step} "
                f"({shutil.disk_usage(self.directory).free / 1e6:.0f} MB free); free some space "
                "and rerun to resume from the previous checkpoint"
            ) from None

    def save_best(self, step: int, state, meta: dict, metrics: dict) -> None:
        if self._best is None or step in self._best.all_steps():
            return
        check_free_space(self.directory, tree_nbytes(state), f"the best checkpoint (step {step})")
        self._best.save(
            step, args=self._args(state, meta), metrics={k: float(v) for k, v in metrics.items()}, force=True
        )
        self._best.wait_until_finished()

    def latest_step(self) -> int | None:
        return self._latest.latest_step()

    def best_step(self) -> int | None:
        return None if self._best is None else self._best.best_step()

    def restore_resumable(self, abstract_state, say=print):
        """``(state, meta, step)`` of the newest resume checkpoint that restores, or None when there is none.

        A damaged one (a kill or a disk error mid-write, a bad sector) is moved to ``latest/<step>.damaged``
        with one line, and the one before it is tried: training goes on from the last good step, and saves
        the damaged step anew when it gets there. When none restores, one :class:`CheckpointError`."""
        latest = self.directory / "latest"
        moved = []
        for step in sorted(self._latest.all_steps(), reverse=True):
            try:
                state, meta = self.restore(abstract_state, step)
                return state, meta, step
            except CheckpointError:
                raise  # another structure: not damage
            except Exception as e:  # orbax / tensorstore / JSON errors of a damaged step
                cause = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
                dest = latest / f"{step}.damaged"
                n = 1
                while dest.exists():
                    n += 1
                    dest = latest / f"{step}.damaged-{n}"
                os.replace(latest / str(step), dest)
                self._latest.reload()
                moved.append(dest.name)
                say(f"{latest / str(step)}: damaged checkpoint ({type(e).__name__}: {cause}); moved to {dest.name}")
        if moved:
            raise CheckpointError(
                f"{latest}: no resume checkpoint restores ({', '.join(moved)} damaged, moved aside); "
                "rerun to train from the start"
            )
        return None

    def restore(self, abstract_state, step: int | None = None, *, best: bool = False):
        """``(state, meta)`` of ``step`` (default: newest / best), shaped like ``abstract_state``."""
        mngr = self._best if best else self._latest
        if mngr is None:
            raise CheckpointError("no best-checkpoint manager (best_metric not set)")
        step = (mngr.best_step() if best else mngr.latest_step()) if step is None else step
        if step is None:
            raise CheckpointError(f"{self.directory}: no checkpoint to restore")
        try:
            out = mngr.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(_abstract(abstract_state)), meta=ocp.args.JsonRestore()
                ),
            )
        except ValueError as e:
            if "tree structures do not match" not in str(e):
                raise
            raise CheckpointError(
                f"{self.directory}: checkpoint {step} holds a train state of another structure (saved by another "
                f"version of hpe_jax, e.g. before the lr schedule's length moved into the optimizer state); "
                f"move {self.directory} aside to train this run from the start"
            ) from None
        return out["state"], out["meta"]

    def close(self):
        self._latest.close()
        if self._best is not None:
            self._best.close()


# ---------------------------------------------------------------------------------------------------
# Model exports.


def export_model(path, params, batch_stats, meta: dict, *, overwrite: bool = True) -> Path:
    """Write an inference/initialisation export atomically (tmp dir, then rename)."""
    path = Path(path).absolute()
    if path.exists() and not overwrite:
        raise CheckpointError(f"{path} exists")
    check_free_space(path.parent, tree_nbytes((params, batch_stats)), "the model export")
    with atomic_directory(path) as tmp:
        ckpt = ocp.StandardCheckpointer()
        # What the weights were made for, kept inside their checkpoint too: an edited model.json is caught.
        sealed = {k: meta[k] for k in SEALED_FIELDS if k in meta}
        ckpt.save(tmp / "weights", {"params": params, "batch_stats": batch_stats}, custom_metadata={SEAL: sealed})
        ckpt.wait_until_finished()
        ckpt.close()
        (tmp / MODEL_META).write_text(json.dumps(meta, indent=1, sort_keys=True, default=_json_default))
    return path


def _json_default(x):
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


EXPORT_FORMAT, EXPORT_VERSION = "hpe_jax.nn.model", 1


def model_record(
    depth: int,
    image_size: int,
    *,
    angle_mode: str = "centre",
    eval_k: float = 0.2,
    dtype: str = "float32",
    config: dict | None = None,
    **extra,
) -> dict:
    """A complete ``model.json`` for a ResNet-``depth`` export (what :func:`validate_model_meta` checks),
    plus ``extra`` keys (provenance)."""
    return {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "depth": depth,
        "dtype": dtype,
        "image_size": int(image_size),
        "latent_dim": latent_dim_of(depth),
        "angle_mode": angle_mode,
        "normalisation": "imagenet",
        "eval_k": eval_k,
        "config": config,
        **extra,
    }


def read_model_meta(path) -> dict:
    """An export's ``model.json``, validated (:func:`validate_model_meta`): one :class:`CheckpointError`
    naming the file and the field for anything missing, mistyped or out of range."""
    path = Path(path)
    meta_file = path / MODEL_META
    if not meta_file.is_file():
        raise CheckpointError(f"{path}: not a model export (no {MODEL_META}); train one or import weights first")
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{meta_file}: damaged, not valid JSON ({e})") from None
    validate_model_meta(meta, meta_file)
    return meta


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def validate_model_meta(meta, where) -> None:
    """Schema, types and ranges of an export's metadata, and its agreement with the config it records."""

    def bad(field, why):
        raise CheckpointError(f"{where}: field {field!r} {why}")

    if not isinstance(meta, dict):
        raise CheckpointError(
            f"{where}: not a JSON object (a {type(meta).__name__}); not a model export's {MODEL_META}"
        )
    if meta.get("format") != EXPORT_FORMAT:
        bad("format", f"is {meta.get('format')!r}, not {EXPORT_FORMAT!r}")
    if meta.get("version") != EXPORT_VERSION:
        bad("version", f"is {meta.get('version')!r}; this hpe_jax reads version {EXPORT_VERSION}")
    depth = meta.get("depth")
    if not _is_int(depth) or depth not in DEPTHS:
        bad("depth", f"must be one of {sorted(DEPTHS)}, got {depth!r}")
    if meta.get("dtype", "float32") not in DTYPE_NAMES:
        bad("dtype", f"must be one of {list(DTYPE_NAMES)}, got {meta.get('dtype')!r}")
    size = meta.get("image_size")
    if not _is_int(size) or not 32 <= size <= MAX_IMAGE_SIZE:
        bad("image_size", f"must be an integer in [32, {MAX_IMAGE_SIZE}], got {size!r}")
    if meta.get("latent_dim") != latent_dim_of(depth):
        bad("latent_dim", f"is {meta.get('latent_dim')!r}, but a ResNet-{depth} pools {latent_dim_of(depth)}-d latents")
    if meta.get("angle_mode", "centre") not in EXPECTATION_MODES:
        bad("angle_mode", f"must be one of {EXPECTATION_MODES}, got {meta.get('angle_mode')!r}")
    norm = meta.get("normalisation", "imagenet")
    if norm not in NORMALISATIONS:
        raise CheckpointError(
            f"{where}: field 'normalisation': normalisation {norm!r} is not supported (only {NORMALISATIONS})"
        )
    k = meta.get("eval_k", 0.2)
    if not isinstance(k, (int, float)) or isinstance(k, bool) or not 0 < k <= 1:
        bad("eval_k", f"must be a number in (0, 1], got {k!r}")
    cfg = meta.get("config")
    if cfg is not None:
        if not isinstance(cfg, dict):
            bad("config", f"must be an object or null, got a {type(cfg).__name__}")
        for field in ("depth", "image_size", "eval_k"):
            if field in cfg and field in meta and cfg[field] != meta[field]:
                bad(field, f"is {meta[field]!r}, but the config the model was trained with has {cfg[field]!r}")


def weights_summary(path) -> dict:
    """What an export's weights are, read from orbax's metadata without loading them: ``depth`` (from the
    blocks per stage and the block type), ``latent_dim`` and ``bins`` (from the yaw head's kernel)."""
    path = Path(path).absolute()
    try:
        tree = ocp.StandardCheckpointer().metadata(path / "weights").item_metadata.tree
    except Exception as e:  # orbax raises several types for a missing or damaged checkpoint
        raise CheckpointError(
            f"{path / 'weights'}: unreadable weights ({type(e).__name__}: {_first_line(e)})"
        ) from None
    params = tree.get("params", {})
    try:
        blocks = tuple(len(params[f"layer{i}"]) for i in range(1, 5))
        kind = "bottleneck" if "conv3" in params["layer1"]["0"] else "basic"
        kernel = params["fc_yaw"]["kernel"].shape
    except (KeyError, TypeError, AttributeError):
        raise CheckpointError(f"{path / 'weights'}: not a HeadPoseResNet's weights (no layer1-4 / fc_yaw)") from None
    depth = next((d for d, spec in DEPTHS.items() if spec == (kind, blocks)), None)
    return {"depth": depth, "blocks": blocks, "block": kind, "latent_dim": int(kernel[0]), "bins": int(kernel[1])}


SEAL = "hpe_jax_export"  # the key of the weights checkpoint's custom metadata
# model.json fields no parameter shape fixes (a ResNet pools any input size), sealed in the checkpoint.
SEALED_FIELDS = ("image_size", "angle_mode", "depth", "latent_dim")


def check_sealed_fields(path, meta: dict) -> None:
    """``model.json`` says what the weights' checkpoint recorded when they were exported (input size,
    decoding); an export of an older version, which sealed nothing, passes."""
    where = Path(path) / MODEL_META
    try:
        sealed = json.loads((Path(path) / "weights" / "_CHECKPOINT_METADATA").read_text()).get("custom_metadata")
    except (OSError, ValueError):
        return
    sealed = (sealed or {}).get(SEAL) or {}
    config = meta.get("config") if isinstance(meta.get("config"), dict) else {}
    for key, value in sealed.items():
        in_config = config.get(key) if config.get(key) is not None else value  # None there: resolved at the top
        for field, got in ((key, meta.get(key)), (f"config.{key}", in_config)):
            if got != value:
                raise CheckpointError(
                    f"{where}: field {field!r} is {got!r}, but these weights were exported with {key} = {value!r} "
                    f"(recorded in {Path(path) / 'weights'}); restore the field, or export the model again"
                )


def check_weights_agree(path, meta: dict) -> None:
    """The recorded depth and latent size agree with the weights, the heads have the 66 bins, and the fields
    sealed in the checkpoint are unchanged (:func:`check_sealed_fields`)."""
    w = weights_summary(path)
    where = Path(path) / MODEL_META
    if w["depth"] != meta["depth"]:
        raise CheckpointError(
            f"{where}: field 'depth' is {meta['depth']}, but the weights are "
            + (f"a ResNet-{w['depth']}" if w["depth"] else f"{w['block']} blocks {w['blocks']}")
        )
    if w["latent_dim"] != meta["latent_dim"] or w["bins"] != NUM_BINS:
        raise CheckpointError(
            f"{where}: the heads' kernels are {w['latent_dim']} x {w['bins']}, expected "
            f"{meta['latent_dim']} x {NUM_BINS} (field 'latent_dim', {NUM_BINS} bins)"
        )
    check_sealed_fields(path, meta)


def _first_line(e: Exception, limit: int = 200) -> str:
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return text if len(text) <= limit else text[:limit] + " ..."


def load_weights(path, abstract_params, abstract_batch_stats):
    """``(params, batch_stats)`` of an export, checked against its metadata and the expected tree."""
    path = Path(path).absolute()
    meta = read_model_meta(path)
    check_weights_agree(path, meta)
    ckpt = ocp.StandardCheckpointer()
    try:
        out = ckpt.restore(
            path / "weights", {"params": _abstract(abstract_params), "batch_stats": _abstract(abstract_batch_stats)}
        )
    except Exception as e:  # orbax raises several types for structure/shape mismatches
        raise CheckpointError(
            f"{path}: weights do not match the expected model ({type(e).__name__}: {_first_line(e)})"
        ) from None
    finally:
        ckpt.close()
    return out["params"], out["batch_stats"]


def load_model(path, *, conv_path: str = "auto"):
    """Restore an export as an NNX model: ``(model, meta)``; ``meta['angle_mode']`` says how to decode."""
    meta = read_model_meta(path)
    # Abstract model: shapes only, no (slow on CPU) initialiser computation before the restore.
    graphdef, params, batch_stats = abstract_split(int(meta["depth"]), conv_path, meta.get("dtype", "float32"))
    p, bs = load_weights(path, params.to_pure_dict(), batch_stats.to_pure_dict())
    return nnx.merge(graphdef, nnx.State(p), nnx.State(bs)), meta


def fingerprint(path) -> str:
    """sha256 over an export's files (names and bytes): identifies the teacher a store was built with."""
    path = Path(path)
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file())
    if not files:
        raise CheckpointError(f"{path}: empty or missing model export")
    for f in files:
        h.update(str(f.relative_to(path)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()
