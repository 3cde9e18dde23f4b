"""Safe import of PyTorch ResNet weights (torchvision ImageNet, Hopenet / OcclusionHPE) as model exports.

``python -m hpe_jax.pretrained import WEIGHTS_FILE --out EXPORT_DIR [--kind auto|torchvision|hopenet]``

Reading: :func:`hpe_jax.harness.torch_reader.read_torch_file` (never executes code from the file).

Mapping into :class:`hpe_jax.nn.model.HeadPoseResNet` (module names follow torchvision's): conv weights
OIHW -> HWIO, BatchNorm ``weight/bias/running_mean/running_var`` -> ``scale/bias/mean/var``, Linear
``weight [out, in]`` -> ``kernel [in, out]``. Depth is read from the keys (``conv3`` -> Bottleneck,
block counts -> 18/34/50). Strict: every model parameter must come from the file (torchvision imports:
every backbone parameter; the heads are freshly initialised from ``seed``), keys other than
:data:`IGNORED_KEY_PATTERN` are an error, and shapes must match.

Decoding: Hopenet weights were trained with ``expected_angle(mode="hopenet")`` (bin left edges), so
Hopenet imports record ``angle_mode: "hopenet"``; torchvision imports record ``"centre"``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import re
import sys
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from hpe_jax.core.names import DEPTHS, IMPORT_KINDS, IMPORTED_IMAGE_SIZE
from hpe_jax.harness.torch_reader import WeightsImportError, read_torch_file
from hpe_jax.nn.checkpoint import MODEL_META, CheckpointError, export_model, model_record
from hpe_jax.nn.model import abstract_split, create_model

HEAD_NAMES = ("fc_yaw", "fc_pitch", "fc_roll")
IMPORTED_EVAL_K = 0.2  # Hopenet's test-time box loosening
# Keys a torchvision / Hopenet file has that the model does not: the ImageNet classifier, Hopenet's
# vestigial fc_finetune (2048 + 3 -> 3, never used in its forward), BatchNorm's step counter.
IGNORED_KEY_PATTERN = re.compile(r"^(fc|fc_finetune)\.(weight|bias)$|(^|\.)num_batches_tracked$")
CONTAINER_KEYS = ("state_dict", "model_state_dict", "model")  # training checkpoints wrapping a state dict
# ---------------------------------------------------------------------------------------------------
# State dict -> HeadPoseResNet parameters.


def extract_state_dict(obj, source: str) -> tuple[dict[str, np.ndarray], str | None]:
    """``(state dict, stripped prefix)``: unwraps ``{"state_dict": ...}`` containers and ``module.``."""
    if isinstance(obj, dict) and not _is_tensor_dict(obj):
        inner = [k for k in CONTAINER_KEYS if isinstance(obj.get(k), dict) and _is_tensor_dict(obj[k])]
        if inner:
            obj = obj[inner[0]]
    if not isinstance(obj, dict) or not _is_tensor_dict(obj):
        what = f"a dict with keys {sorted(map(str, obj))[:6]}" if isinstance(obj, dict) else type(obj).__name__
        raise WeightsImportError(f"{source}: not a state dict of tensors (found {what})")
    prefix = "module." if all(k.startswith("module.") for k in obj) else None  # nn.DataParallel
    if prefix:
        obj = {k[len(prefix) :]: v for k, v in obj.items()}
    return dict(obj), prefix


def _is_tensor_dict(d: dict) -> bool:
    return bool(d) and all(isinstance(k, str) and isinstance(v, np.ndarray) for k, v in d.items())


def _block_counts(keys) -> tuple[int, ...]:
    counts = []
    for stage in range(1, 5):
        idx = {int(m.group(1)) for k in keys if (m := re.match(rf"layer{stage}\.(\d+)\.", k))}
        counts.append(max(idx) + 1 if idx else 0)
    return tuple(counts)


KNOWN_UNSUPPORTED = {("bottleneck", (3, 4, 23, 3)): "ResNet-101", ("bottleneck", (3, 8, 36, 3)): "ResNet-152"}


def detect_depth(keys, source: str = "state dict") -> int:
    """ResNet depth from torchvision-style keys: Bottleneck ``conv3`` -> 50, block counts -> 18 / 34."""
    keys = list(keys)
    if "conv1.weight" not in keys or not any(k.startswith("layer4.") for k in keys):
        raise WeightsImportError(
            f"{source}: not a torchvision-style ResNet state dict (no conv1.weight / layer4.*; first keys: {keys[:4]})"
        )
    block = "bottleneck" if any(re.match(r"layer1\.\d+\.conv3\.", k) for k in keys) else "basic"
    counts = _block_counts(keys)
    for depth, spec in DEPTHS.items():
        if spec == (block, counts):
            return depth
    name = KNOWN_UNSUPPORTED.get((block, counts), f"a {block}-block ResNet with blocks {counts}")
    raise WeightsImportError(f"{source}: {name} is not supported (ResNet-18/34/50 only)")


def _torch_name(path: tuple) -> str:
    """Model pure-dict path -> torchvision key, e.g. ``(layer1, 0, downsample, bn, var)`` ->
    ``layer1.0.downsample.1.running_var``."""
    parts = [str(p) for p in path[:-1]]
    parts = [{"conv": "0", "bn": "1"}[p] if i and parts[i - 1] == "downsample" else p for i, p in enumerate(parts)]
    leaf = {"kernel": "weight", "scale": "weight", "bias": "bias", "mean": "running_mean", "var": "running_var"}[
        path[-1]
    ]
    return ".".join(parts + [leaf])


def _to_model_layout(w: np.ndarray) -> np.ndarray:
    """torch layout -> ours: conv OIHW -> HWIO, Linear [out, in] -> [in, out]; vectors unchanged."""
    if w.ndim == 4:
        return w.transpose(2, 3, 1, 0)
    if w.ndim == 2:
        return w.T
    return w


def _torch_shape(model_shape: tuple) -> tuple:
    if len(model_shape) == 4:
        h, w, i, o = model_shape
        return (o, i, h, w)
    if len(model_shape) == 2:
        return tuple(reversed(model_shape))
    return tuple(model_shape)


def _flatten(tree, prefix=()):
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _flatten(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def _set_path(tree: dict, path: tuple, value):
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


@dataclasses.dataclass
class ImportedWeights:
    depth: int
    kind: str  # "torchvision" or "hopenet"
    params: dict  # pure dicts shaped like hpe_jax.training.train.split_model's
    batch_stats: dict
    latent_dim: int
    imported_keys: list[str]
    ignored_keys: list[str]
    initialised: list[str]  # model modules not from the file (torchvision: the three heads)

    @property
    def angle_mode(self) -> str:
        return "hopenet" if self.kind == "hopenet" else "centre"


@functools.cache
def _abstract_model(depth: int):
    # Shapes only (a concrete ResNet-50 init costs ~10 s of CPU here), from the split the export's runner
    # uses too: one ~1.5 s trace a process, not two (the conv path changes no parameter).
    _, params, batch_stats = abstract_split(depth)
    params = params.to_pure_dict()
    return params["fc_yaw"]["kernel"].shape[0], params, batch_stats.to_pure_dict()


def fresh_heads(depth: int, seed: int) -> dict:
    """The heads exactly as ``create_model(depth, seed=seed)`` initialises them (jit drops the backbone)."""

    def heads():
        model = create_model(depth, conv_path="lax", seed=seed)
        return {name: nnx.state(getattr(model, name), nnx.Param).to_pure_dict() for name in HEAD_NAMES}

    return jax.tree.map(np.asarray, jax.jit(heads)())


def resolve_kind(keys, kind: str, source: str) -> str:
    if kind not in IMPORT_KINDS:
        raise ValueError(f"kind must be one of {IMPORT_KINDS}, got {kind!r}")
    has_heads = any(k.split(".")[0] in HEAD_NAMES for k in keys)
    if kind == "auto":
        return "hopenet" if has_heads else "torchvision"
    if kind == "torchvision" and has_heads:
        raise WeightsImportError(
            f"{source}: has Hopenet heads ({', '.join(HEAD_NAMES)}); import it with --kind hopenet or auto"
        )
    return kind


def _take(state_dict, abstract: dict, skip: tuple, source: str):
    """Fill a pure dict shaped like ``abstract`` from ``state_dict``: ``(tree, used, missing, mismatched)``."""
    out, used, missing, mismatched = {}, [], [], []
    for path, spec in _flatten(abstract):
        if path[0] in skip:
            continue
        key = _torch_name(path)
        if key not in state_dict:
            missing.append(key)
            continue
        used.append(key)
        w = state_dict[key]
        if w.shape != _torch_shape(spec.shape):
            mismatched.append(f"{key}: file {tuple(w.shape)} vs model {_torch_shape(spec.shape)}")
        elif not (np.issubdtype(w.dtype, np.floating) or w.dtype.name == "bfloat16"):
            raise WeightsImportError(f"{source}: {key} has dtype {w.dtype}, expected floating point")
        else:
            w32 = w.astype(np.float32)
            bad = int(np.size(w32) - np.count_nonzero(np.isfinite(w32)))
            if bad:  # a model with NaN / inf weights predicts NaN: refused, not imported
                raise WeightsImportError(f"{source}: {key} has {bad} value(s) that are not finite (NaN or inf)")
            _set_path(out, path, np.ascontiguousarray(_to_model_layout(w32)))
    return out, used, missing, mismatched


def convert_state_dict(
    state_dict: dict[str, np.ndarray], *, kind: str = "auto", seed: int = 0, source: str = "state dict"
) -> ImportedWeights:
    """Map a torchvision / Hopenet state dict (prefix already stripped) onto the model, strictly."""
    depth = detect_depth(state_dict, source)
    kind = resolve_kind(state_dict, kind, source)
    latent_dim, abstract_params, abstract_stats = _abstract_model(depth)
    initialised = list(HEAD_NAMES) if kind == "torchvision" else []
    params, used_p, missing_p, bad_p = _take(state_dict, abstract_params, tuple(initialised), source)
    stats, used_s, missing_s, bad_s = _take(state_dict, abstract_stats, (), source)
    what = f"a ResNet-{depth} ({kind})"
    if missing_p + missing_s:
        missing = missing_p + missing_s
        raise WeightsImportError(
            f"{source}: {len(missing)} model parameter(s) missing for {what}: {_short_list(missing)}"
        )
    if bad_p + bad_s:
        bad = bad_p + bad_s
        raise WeightsImportError(f"{source}: {len(bad)} shape mismatch(es) for {what}: {_short_list(bad)}")
    used = set(used_p + used_s)
    leftover = sorted(set(state_dict) - used)
    unexpected = [k for k in leftover if not IGNORED_KEY_PATTERN.search(k)]
    if unexpected:
        raise WeightsImportError(f"{source}: {len(unexpected)} unexpected key(s) for {what}: {_short_list(unexpected)}")
    if initialised:  # after the checks: the jitted init is not worth paying for a file that fails
        params.update(fresh_heads(depth, seed))
    return ImportedWeights(depth, kind, params, stats, latent_dim, sorted(used), leftover, initialised)


def _short_list(items: list[str], n: int = 6) -> str:
    return ", ".join(items[:n]) + (f", ... ({len(items) - n} more)" if len(items) > n else "")


# ---------------------------------------------------------------------------------------------------
# Export.


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def export_meta(
    w: ImportedWeights,
    *,
    source_file: Path,
    sha256: str,
    reader: str,
    prefix: str | None,
    seed: int,
    image_size: int = IMPORTED_IMAGE_SIZE,
) -> dict:
    """``model.json`` of an import: the keys of :func:`hpe_jax.training.train.model_meta` plus provenance."""
    return model_record(
        w.depth,
        image_size,
        angle_mode=w.angle_mode,
        eval_k=IMPORTED_EVAL_K,
        name=source_file.stem,
        source={
            "file": source_file.name,
            "sha256": sha256,
            "kind": w.kind,
            "reader": reader,
            "stripped_prefix": prefix,
            "imported_tensors": len(w.imported_keys),
            "ignored_keys": w.ignored_keys,
            "initialised": w.initialised,
            "seed": seed if w.initialised else None,
        },
    )


def _check_out_dir(out: Path):
    """Refuse to replace anything but an earlier model export (export_model deletes the old directory)."""
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MODEL_META).is_file())):
        raise WeightsImportError(f"{out}: exists and is not a model export; refusing to overwrite it")


def import_weights(
    weights_file,
    out_dir,
    *,
    kind: str = "auto",
    seed: int = 0,
    reader: str = "auto",
    image_size: int = IMPORTED_IMAGE_SIZE,
) -> dict:
    """Read, convert and export ``weights_file`` to ``out_dir``; returns the export's metadata.
    ``image_size`` is the input side the export records (a ResNet pools globally: any side >= 32 runs)."""
    weights_file, out_dir = Path(weights_file), Path(out_dir)
    _check_out_dir(out_dir)
    obj, used_reader = read_torch_file(weights_file, reader=reader)
    state_dict, prefix = extract_state_dict(obj, weights_file.name)
    weights = convert_state_dict(state_dict, kind=kind, seed=seed, source=weights_file.name)
    meta = export_meta(
        weights,
        source_file=weights_file,
        sha256=sha256_file(weights_file),
        reader=used_reader,
        prefix=prefix,
        seed=seed,
        image_size=image_size,
    )
    export_model(out_dir, weights.params, weights.batch_stats, meta)
    return meta


def summary(meta: dict, out_dir) -> str:
    src = meta["source"]
    ignored = src["ignored_keys"]
    counters = [k for k in ignored if k.endswith("num_batches_tracked")]
    shown = [k for k in ignored if k not in counters] + (
        [f"{len(counters)} x *.num_batches_tracked"] if counters else []
    )
    return "\n".join(
        [
            f"imported ResNet-{meta['depth']} ({src['kind']}) from {src['file']} [sha256 {src['sha256'][:12]}, "
            f"reader {src['reader']}{', stripped ' + repr(src['stripped_prefix']) if src['stripped_prefix'] else ''}]",
            f"  tensors imported: {src['imported_tensors']}",
            f"  ignored keys ({len(ignored)}): {', '.join(shown) or 'none'}",
            f"  freshly initialised (seed {src['seed']}): {', '.join(src['initialised'])}"
            if src["initialised"]
            else "  freshly initialised: none",
            f"  angle_mode: {meta['angle_mode']}, image_size {meta['image_size']}, latent_dim {meta['latent_dim']}",
            f"  export: {out_dir}",
        ]
    )


def run_cli(args) -> int:
    """The command once its arguments are parsed (:mod:`hpe_jax.cli`)."""
    try:
        meta = import_weights(
            args.weights_file, args.out, kind=args.kind, seed=args.seed, reader=args.reader, image_size=args.image_size
        )
    except (WeightsImportError, CheckpointError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary(meta, args.out))
    return 0
