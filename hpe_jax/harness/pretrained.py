"""Safe import of PyTorch ResNet weights (torchvision ImageNet, Hopenet / OcclusionHPE) as model exports.

``python -m hpe_jax.pretrained import WEIGHTS_FILE --out EXPORT_DIR [--kind auto|torchvision|hopenet]``

Reading (never executes code from the file):

* ``reader="restricted"``: a torch-free reader for both ``torch.save`` formats — the zip archive of
  torch >= 1.6 (``<name>/data.pkl`` + ``<name>/data/<key>`` records) and the legacy stream of torch 0.4 - 1.5
  (magic number, protocol, sys info, the pickle, storage keys, raw storages; Hopenet's ``.pkl`` files). Its
  unpickler resolves only the globals a tensor state dict needs (``collections.OrderedDict``,
  ``torch._utils._rebuild_tensor{,_v2}``, ``torch._utils._rebuild_parameter{,_with_state}``,
  ``torch[.cuda].<Type>Storage``) to local stand-ins that build numpy arrays; any other global (a
  ``__reduce__`` payload such as ``os.system``, a pickled ``nn.Module``) is refused with
  :class:`UnsafeWeightsError` before anything is called.
* ``reader="torch"``: ``torch.load(path, map_location="cpu", weights_only=True)`` (needs the ``torch``
  extra).
* ``reader="auto"`` (default): the restricted reader, falling back to torch only for formats it does
  not parse (the pre-2018 tar format, big-endian legacy files). Refusals and corrupt files never fall
  back.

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

import collections
import dataclasses
import functools
import hashlib
import importlib.util
import io
import os
import pickle
import re
import struct
import sys
import zipfile
from pathlib import Path
from typing import Any

import jax
import ml_dtypes  # numpy has no bfloat16
import numpy as np
from flax import nnx

from hpe_jax.core.spec import DEPTHS, IMPORT_KINDS, IMPORT_READERS, IMPORTED_IMAGE_SIZE
from hpe_jax.nn.checkpoint import MODEL_META, CheckpointError, export_model, model_record
from hpe_jax.nn.model import create_model

HEAD_NAMES = ("fc_yaw", "fc_pitch", "fc_roll")
IMPORTED_EVAL_K = 0.2  # Hopenet's test-time box loosening
# Keys a torchvision / Hopenet file has that the model does not: the ImageNet classifier, Hopenet's
# vestigial fc_finetune (2048 + 3 -> 3, never used in its forward), BatchNorm's step counter.
IGNORED_KEY_PATTERN = re.compile(r"^(fc|fc_finetune)\.(weight|bias)$|(^|\.)num_batches_tracked$")
CONTAINER_KEYS = ("state_dict", "model_state_dict", "model")  # training checkpoints wrapping a state dict
TORCH_MAGIC_NUMBER = 0x1950A86A20F9469CFC6C  # torch/serialization.py, legacy stream format
TORCH_PROTOCOL_VERSION = 1001


class WeightsImportError(ValueError):
    """A weight file that cannot be imported; the message is one line naming the file and the cause."""


class UnsafeWeightsError(WeightsImportError):
    """The pickle references a global that is not a tensor-rebuild function (it may carry code)."""


class UnsupportedFormatError(WeightsImportError):
    """A valid-looking file in a format the restricted reader does not parse (torch may)."""

    def __init__(self, message: str):
        super().__init__(f"{message}: not readable without torch (with torch installed, reader 'auto' uses torch.load)")


# ---------------------------------------------------------------------------------------------------
# Restricted reader: torch's pickle formats into numpy arrays, without torch and without running code.


def _bfloat16():
    return np.dtype(ml_dtypes.bfloat16)


STORAGE_DTYPES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "BFloat16Storage": "bfloat16",
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}


@dataclasses.dataclass(frozen=True)
class _StorageType:
    """Stand-in for ``torch.FloatStorage`` & co. inside persistent ids: only its dtype is used."""

    name: str

    @property
    def dtype(self) -> np.dtype:
        d = STORAGE_DTYPES[self.name]
        return _bfloat16() if d == "bfloat16" else np.dtype(d)


@dataclasses.dataclass
class _Storage:
    """A flat typed buffer; legacy files fill ``data`` after the pickle, views slice a root storage."""

    dtype: np.dtype
    numel: int
    data: np.ndarray | None = None
    base: _Storage | None = None
    base_offset: int = 0

    def array(self) -> np.ndarray | None:
        if self.base is not None:
            root = self.base.array()
            return None if root is None else root[self.base_offset : self.base_offset + self.numel]
        return self.data


@dataclasses.dataclass(frozen=True)
class _TensorRef:
    """A tensor whose storage may not be read yet (legacy files put the bytes after the pickle)."""

    storage: _Storage
    offset: int
    size: tuple
    stride: tuple


def _is_int_tuple(x) -> bool:
    return isinstance(x, tuple) and all(isinstance(v, int) and not isinstance(v, bool) for v in x)


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored):
    # _ignored: requires_grad, backward_hooks (an empty OrderedDict), metadata — irrelevant for weights.
    if not (
        isinstance(storage, _Storage)
        and isinstance(storage_offset, int)
        and _is_int_tuple(size)
        and _is_int_tuple(stride)
        and len(size) == len(stride)
    ):
        raise pickle.UnpicklingError("malformed tensor record")
    return _TensorRef(storage, storage_offset, size, stride)


def _rebuild_parameter(data, *_ignored):
    # nn.Parameter(data, requires_grad) [, backward_hooks, state]: the weights are ``data``.
    if not isinstance(data, _TensorRef):
        raise pickle.UnpicklingError("malformed parameter record")
    return data


SAFE_GLOBALS = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,  # torch <= 0.3
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,  # torch >= 0.4
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
}


class _RestrictedUnpickler(pickle.Unpickler):
    """Resolves only :data:`SAFE_GLOBALS` and storage types; persistent ids go to ``storage_for``."""

    def __init__(self, file, *, source: str, storage_for=None):
        # encoding="utf-8": Python 2 pickles (Hopenet's) store names as byte strings.
        super().__init__(file, encoding="utf-8")
        self._source = source
        self._storage_for = storage_for

    def find_class(self, module, name):
        if (module, name) in SAFE_GLOBALS:
            return SAFE_GLOBALS[(module, name)]
        if module in ("torch", "torch.cuda") and name in STORAGE_DTYPES:
            return _StorageType(name)
        raise UnsafeWeightsError(
            f"{self._source}: refused: the pickle references the global {module}.{name}, which is not a "
            "tensor-rebuild function; a weight file should contain tensors only (this one may carry code)"
        )

    def persistent_load(self, pid):
        if self._storage_for is None:
            raise pickle.UnpicklingError("unexpected persistent id")
        return self._storage_for(pid)


def _restricted_load(f, source: str, storage_for=None):
    return _RestrictedUnpickler(f, source=source, storage_for=storage_for).load()


def _storage_record(pid, *, legacy: bool):
    """``(storage_type, key, numel, view)`` of a persistent id, checked."""
    want = 6 if legacy else 5
    if not (isinstance(pid, tuple) and len(pid) == want and pid[0] == "storage"):
        raise pickle.UnpicklingError(f"unexpected persistent id {str(pid)[:80]}")
    storage_type, key, numel = pid[1], str(pid[2]), pid[4]
    if not isinstance(storage_type, _StorageType) or not isinstance(numel, int) or numel < 0:
        raise pickle.UnpicklingError("malformed storage record")
    return storage_type, key, numel, (pid[5] if legacy else None)


def _read_zip_format(path: Path, source: str):
    with zipfile.ZipFile(path) as zf:
        pickles = [n for n in zf.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pickles) != 1:
            raise WeightsImportError(f"{source}: a zip archive without a torch.save data.pkl (is it a weight file?)")
        prefix = pickles[0][: -len("data.pkl")]
        names = set(zf.namelist())
        byteorder = zf.read(prefix + "byteorder").decode().strip() if prefix + "byteorder" in names else "little"
        storages: dict[str, _Storage] = {}

        def storage_for(pid):
            storage_type, key, numel, _ = _storage_record(pid, legacy=False)
            if key not in storages:
                dtype = storage_type.dtype
                name = f"{prefix}data/{key}"
                if name not in names or zf.getinfo(name).file_size != numel * dtype.itemsize:
                    raise WeightsImportError(f"{source}: storage record {name} is missing or has the wrong size")
                data = np.frombuffer(zf.read(name), dtype=dtype)
                storages[key] = _Storage(dtype, numel, data.byteswap() if byteorder != sys.byteorder else data)
            return storages[key]

        return _restricted_load(io.BytesIO(zf.read(pickles[0])), source, storage_for)


def _read_legacy_format(f, source: str):
    """torch 0.4 - 1.5 stream (``_use_new_zipfile_serialization=False``): see torch's ``_legacy_load``."""
    try:
        magic = _restricted_load(f, source)
    except WeightsImportError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, KeyError, IndexError, AttributeError) as e:
        raise WeightsImportError(
            f"{source}: not a torch.save file (neither a zip archive nor a torch pickle stream)"
        ) from e
    if magic != TORCH_MAGIC_NUMBER:
        raise WeightsImportError(f"{source}: not a torch.save file (no torch magic number)")
    if _restricted_load(f, source) != TORCH_PROTOCOL_VERSION:
        raise UnsupportedFormatError(f"{source}: unsupported torch legacy protocol version")
    sys_info = _restricted_load(f, source)
    if not isinstance(sys_info, dict) or not sys_info.get("little_endian", True):
        raise UnsupportedFormatError(f"{source}: big-endian legacy torch file")
    storages: dict[str, _Storage] = {}

    def storage_for(pid):
        storage_type, key, numel, view = _storage_record(pid, legacy=True)
        root = storages.setdefault(key, _Storage(storage_type.dtype, numel))
        if view is None:
            return root
        view_key, offset, view_numel = view
        if not (0 <= offset and 0 <= view_numel and offset + view_numel <= root.numel):
            raise pickle.UnpicklingError(f"storage view {view!r} outside its root storage")
        view_storage = _Storage(root.dtype, int(view_numel), base=root, base_offset=int(offset))
        return storages.setdefault(str(view_key), view_storage)

    obj = _restricted_load(f, source, storage_for)
    keys = _restricted_load(f, source)
    file_size = os.fstat(f.fileno()).st_size
    for key in keys:
        s = storages.get(str(key))
        if s is None or s.base is not None:
            raise pickle.UnpicklingError(f"storage key {key!r} was not declared")
        (count,) = struct.unpack("<q", f.read(8))  # element count, then the raw little-endian bytes
        nbytes = count * s.dtype.itemsize
        if count != s.numel or f.tell() + nbytes > file_size:
            raise WeightsImportError(f"{source}: storage {key} is truncated or has the wrong size")
        s.data = np.frombuffer(f.read(nbytes), dtype=s.dtype)
    return obj


def _materialise(obj, source: str):
    """Replace every :class:`_TensorRef` in dicts / lists / tuples by a contiguous numpy array."""
    if isinstance(obj, _TensorRef):
        arr = obj.storage.array()
        if arr is None or len(arr) != obj.storage.numel:
            raise WeightsImportError(f"{source}: a tensor's storage was never written (truncated file?)")
        if any(n < 0 for n in obj.size) or any(s < 0 for s in obj.stride) or obj.offset < 0:
            raise WeightsImportError(f"{source}: a tensor has a negative size, stride or offset")
        if 0 in obj.size:
            return np.zeros(obj.size, arr.dtype)
        last = obj.offset + sum((n - 1) * s for n, s in zip(obj.size, obj.stride))
        # Bounds check before as_strided, which would otherwise read outside the buffer.
        if last >= len(arr):
            raise WeightsImportError(f"{source}: a tensor of shape {obj.size} reaches past its storage")
        view = np.lib.stride_tricks.as_strided(
            arr[obj.offset :], shape=obj.size, strides=[s * arr.dtype.itemsize for s in obj.stride], writeable=False
        )
        return np.array(view, copy=True)
    if isinstance(obj, dict):
        return {k: _materialise(v, source) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_materialise(v, source) for v in obj)
    return obj


def read_restricted(path) -> Any:
    """The object ``torch.save`` stored in ``path``, tensors as numpy arrays; refuses any other global."""
    path = Path(path)
    source = path.name
    try:
        if zipfile.is_zipfile(path):
            obj = _read_zip_format(path, source)
        else:
            with open(path, "rb") as f:
                if f.read(262)[257:262] == b"ustar":
                    raise UnsupportedFormatError(f"{source}: torch's pre-2018 tar format")
                f.seek(0)
                obj = _read_legacy_format(f, source)
        return _materialise(obj, source)
    except WeightsImportError:
        raise
    except (
        pickle.UnpicklingError,
        EOFError,
        ValueError,
        TypeError,
        KeyError,
        IndexError,
        AttributeError,
        struct.error,
        zipfile.BadZipFile,
        UnicodeDecodeError,
        MemoryError,
        RecursionError,
    ) as e:
        raise WeightsImportError(
            f"{source}: corrupt or truncated weight file ({type(e).__name__}: {str(e)[:120]})"
        ) from e


def read_with_torch(path) -> Any:
    """``torch.load(path, map_location="cpu", weights_only=True)`` with tensors turned into numpy arrays."""
    path = Path(path)
    try:
        import torch
    except ImportError as e:
        raise WeightsImportError(
            f"{path.name}: reading with torch needs the torch extra (pip install 'hpe_jax[torch]')"
        ) from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # torch words it "Unsupported global: GLOBAL x" or "unsupported GLOBAL x ..." (versions differ).
        forbidden = re.search(r"GLOBAL ([\w.]+)", str(e))
        if forbidden:
            raise UnsafeWeightsError(
                f"{path.name}: refused by torch.load(weights_only=True): the pickle references "
                f"the global {forbidden.group(1)} (it may carry code)"
            ) from e
        raise WeightsImportError(f"{path.name}: torch.load(weights_only=True) failed: {_first_line(e)}") from e
    except Exception as e:  # torch raises RuntimeError/EOFError/... for corrupt files
        raise WeightsImportError(f"{path.name}: torch.load(weights_only=True) failed: {_first_line(e)}") from e

    def to_numpy(x):
        if isinstance(x, torch.Tensor):
            x = x.detach()
            return (x.float() if x.dtype == torch.bfloat16 else x).numpy().copy()
        if isinstance(x, dict):
            return {k: to_numpy(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return type(x)(to_numpy(v) for v in x)
        return x

    return to_numpy(obj)


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:160] if text else ''}"


def read_torch_file(path, *, reader: str = "auto") -> tuple[Any, str]:
    """``(object, reader used)`` of a ``torch.save`` file; tensors come back as numpy arrays."""
    if reader not in IMPORT_READERS:
        raise ValueError(f"reader must be one of {IMPORT_READERS}, got {reader!r}")
    path = Path(path)
    if not path.is_file():
        raise WeightsImportError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    if reader == "torch":
        return read_with_torch(path), "torch"
    try:
        return read_restricted(path), "restricted"
    except UnsupportedFormatError:
        if reader == "restricted" or importlib.util.find_spec("torch") is None:
            raise
        return read_with_torch(path), "torch"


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
    # Shapes only: a concrete ResNet-50 init costs ~10 s of CPU here.
    model = nnx.eval_shape(lambda: create_model(depth, conv_path="lax"))
    _, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return model.latent_dim, params.to_pure_dict(), batch_stats.to_pure_dict()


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
            _set_path(out, path, np.ascontiguousarray(_to_model_layout(w.astype(np.float32))))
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
