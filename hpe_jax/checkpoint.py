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
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from hpe_jax.fsutil import atomic_directory
from hpe_jax.model import create_model

MODEL_META = "model.json"


class CheckpointError(ValueError):
    """A checkpoint or model export that is missing or does not match."""


def _abstract(tree):
    return jax.tree.map(lambda x: x if isinstance(x, jax.ShapeDtypeStruct) else ocp.utils.to_shape_dtype_struct(x), tree)


class TrainCheckpoints:
    """Periodic + best training checkpoints for exact resume."""

    def __init__(self, directory, *, keep: int = 2, best_metric: str | None = None, best_mode: str = "min"):
        self.directory = Path(directory).absolute()
        self.best_metric = best_metric
        # cleanup_tmp_directories: a save interrupted by a kill leaves a tmp dir; remove it on restart.
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False,
                                            cleanup_tmp_directories=True)
        self._latest = ocp.CheckpointManager(self.directory / "latest", options=opts, item_names=("state", "meta"))
        self._best = None
        if best_metric:
            best_opts = ocp.CheckpointManagerOptions(
                max_to_keep=1, create=True, best_fn=lambda m: m[best_metric], best_mode=best_mode,
                enable_async_checkpointing=False, cleanup_tmp_directories=True,
            )
            self._best = ocp.CheckpointManager(self.directory / "best", options=best_opts, item_names=("state", "meta"))

    @staticmethod
    def _args(state, meta):
        return ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))

    def save(self, step: int, state, meta: dict) -> None:
        if step in self._latest.all_steps():
            return
        self._latest.save(step, args=self._args(state, meta), force=True)
        self._latest.wait_until_finished()

    def save_best(self, step: int, state, meta: dict, metrics: dict) -> None:
        if self._best is None or step in self._best.all_steps():
            return
        self._best.save(step, args=self._args(state, meta), metrics={k: float(v) for k, v in metrics.items()}, force=True)
        self._best.wait_until_finished()

    def latest_step(self) -> int | None:
        return self._latest.latest_step()

    def best_step(self) -> int | None:
        return None if self._best is None else self._best.best_step()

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
                args=ocp.args.Composite(state=ocp.args.StandardRestore(_abstract(abstract_state)), meta=ocp.args.JsonRestore()),
            )
        except ValueError as e:
            if "tree structures do not match" not in str(e):
                raise
            raise CheckpointError(
                f"{self.directory}: checkpoint {step} holds a train state of another structure (saved by another "
                f"version of hpe_jax, e.g. before the lr schedule's length moved into the optimizer state); "
                f"move {self.directory} aside to train this run from the start") from None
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
    with atomic_directory(path) as tmp:
        ckpt = ocp.StandardCheckpointer()
        ckpt.save(tmp / "weights", {"params": params, "batch_stats": batch_stats})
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


def read_model_meta(path) -> dict:
    path = Path(path)
    meta_file = path / MODEL_META
    if not meta_file.is_file():
        raise CheckpointError(f"{path}: not a model export (no {MODEL_META}); train one or import weights first")
    return json.loads(meta_file.read_text())


def load_weights(path, abstract_params, abstract_batch_stats):
    """``(params, batch_stats)`` of an export, checked against the expected tree."""
    path = Path(path).absolute()
    read_model_meta(path)
    ckpt = ocp.StandardCheckpointer()
    try:
        out = ckpt.restore(path / "weights", {"params": _abstract(abstract_params), "batch_stats": _abstract(abstract_batch_stats)})
    except Exception as e:  # orbax raises several types for structure/shape mismatches
        raise CheckpointError(f"{path}: weights do not match the expected model ({type(e).__name__}: {e})") from e
    finally:
        ckpt.close()
    return out["params"], out["batch_stats"]


def load_model(path, *, conv_path: str = "auto"):
    """Restore an export as an NNX model: ``(model, meta)``; ``meta['angle_mode']`` says how to decode."""
    meta = read_model_meta(path)
    # Abstract model: shapes only, no (slow on CPU) initialiser computation before the restore.
    model = nnx.eval_shape(lambda: create_model(int(meta["depth"]), conv_path=conv_path, dtype=meta.get("dtype", "float32")))
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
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
