"""Safe import of PyTorch weights as model exports: ResNets (torchvision ImageNet, Hopenet / OcclusionHPE) and
RepVGG (6DRepNet's snapshots, training or deploy form; the ImageNet ``RepVGG-*-train.pth``).

``python -m hpe_jax.pretrained import WEIGHTS_FILE --out EXPORT_DIR [--kind auto|...] [--head bins|6d]``

Reading: :func:`hpe_jax.harness.torch_reader.read_torch_file` (never executes code from the file).

Mapping into :class:`hpe_jax.nn.model.HeadPoseResNet` (module names follow torchvision's): conv weights
OIHW -> HWIO, BatchNorm ``weight/bias/running_mean/running_var`` -> ``scale/bias/mean/var``, Linear
``weight [out, in]`` -> ``kernel [in, out]``. Depth is read from the keys (``conv3`` -> Bottleneck,
block counts -> 18/34/50). Strict: every model parameter must come from the file (torchvision imports:
every backbone parameter; the heads are freshly initialised from ``seed``), keys other than
:data:`IGNORED_KEY_PATTERN` are an error, and shapes must match.

Decoding: Hopenet weights were trained with ``expected_angle(mode="hopenet")`` (bin left edges), so
Hopenet imports record ``angle_mode: "hopenet"``; torchvision imports record ``"centre"``.

RepVGG (:mod:`hpe_jax.nn.repvgg`, 6DRepNet's names): ``layer0..4`` blocks (the ImageNet file's ``stage0..4``),
``rbr_dense`` / ``rbr_1x1`` / ``rbr_identity`` or, deploy form, ``rbr_reparam``, and 6DRepNet's ``linear_reg``
(the ImageNet classifier ``linear`` is not imported: a fresh head). The variant is read from the kernels' shapes
(blocks per stage, widths, groups). A 6DRepNet import records its authors' evaluation protocol (test.py):
Hopenet's box of every pt2d entry at k = 0.2, ``Resize(256) + CenterCrop(224)``, evaluated in the deploy form.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import re
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from hpe_jax.core.arch import BINS, HEAD_PARAMS, HEADS, REPVGG_VARIANTS, RESNET, SIX_D, Arch, repvgg_layout
from hpe_jax.core.names import DEPTHS, IMPORT_KINDS, PAPER_IMAGE_SIZE
from hpe_jax.harness.torch_reader import WeightsImportError, read_torch_file
from hpe_jax.nn.checkpoint import MODEL_META, export_model
from hpe_jax.nn.export_meta import model_record
from hpe_jax.nn.networks import abstract_split, create_model

HEAD_NAMES = tuple(n for names in HEAD_PARAMS.values() for n in names)  # fc_yaw / fc_pitch / fc_roll, linear_reg
IMPORTED_EVAL_K = 0.2  # Hopenet's test-time box loosening
# 6DRepNet's test.py: Resize(256) + CenterCrop(224) of Hopenet's AFLW2000 box (every pt2d entry, k = 0.2).
SIXDREPNET_EVAL = {"eval_geometry": "keep_aspect", "eval_resize": 256 / 224, "eval_box": "all_pt2d"}
REPVGG_KINDS = ("sixdrepnet", "repvgg")
# Keys a torchvision / Hopenet / RepVGG file has that the model does not: the ImageNet classifiers (``fc``,
# RepVGG's ``linear``), Hopenet's vestigial fc_finetune (2048 + 3 -> 3, never used in its forward), BatchNorm's
# step counter.
IGNORED_KEY_PATTERN = re.compile(r"^(fc|fc_finetune|linear)\.(weight|bias)$|(^|\.)num_batches_tracked$")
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
    arch: Arch
    kind: str  # "torchvision", "hopenet", "sixdrepnet" or "repvgg"
    params: dict  # pure dicts shaped like hpe_jax.training.train.split_model's
    batch_stats: dict
    latent_dim: int
    imported_keys: list[str]
    ignored_keys: list[str]
    initialised: list[str]  # model modules not from the file (backbone imports: the head)

    @property
    def angle_mode(self) -> str:
        return "hopenet" if self.kind == "hopenet" else "centre"


@functools.cache
def _abstract_model(arch: Arch):
    # Shapes only (a concrete ResNet-50 init costs ~10 s of CPU here), from the split the export's runner
    # uses too: one ~1.5 s trace a process, not two (the conv path changes no parameter).
    _, params, batch_stats = abstract_split(arch)
    return arch.latent_dim, params.to_pure_dict(), batch_stats.to_pure_dict()


def fresh_heads(arch: int | Arch, seed: int) -> dict:
    """The head exactly as ``create_model(arch, seed=seed)`` initialises it (jit drops the backbone)."""
    arch = arch if isinstance(arch, Arch) else Arch(RESNET, arch)

    def heads():
        model = create_model(arch, conv_path="lax", seed=seed)
        return {name: nnx.state(getattr(model, name), nnx.Param).to_pure_dict() for name in arch.head_params}

    return jax.tree.map(np.asarray, jax.jit(heads)())


def resolve_kind(keys, kind: str, source: str) -> str:
    if kind not in IMPORT_KINDS:
        raise ValueError(f"kind must be one of {IMPORT_KINDS}, got {kind!r}")
    keys = list(keys)
    found = (
        "sixdrepnet"
        if any(k.startswith("linear_reg.") for k in keys)
        else "repvgg"
        if any(k.startswith("stage0.") for k in keys)
        else "hopenet"
        if any(k.split(".")[0] in HEAD_PARAMS[BINS] for k in keys)
        else "torchvision"
    )
    if kind == "auto":
        return found
    if kind == "torchvision" and found == "hopenet":
        raise WeightsImportError(
            f"{source}: has Hopenet heads ({', '.join(HEAD_PARAMS[BINS])}); import it with --kind hopenet or auto"
        )
    if (kind in REPVGG_KINDS) != (found in REPVGG_KINDS) or (kind in REPVGG_KINDS and kind != found):
        raise WeightsImportError(f"{source}: holds {_KIND_WORDS[found]}, not {_KIND_WORDS[kind]} (--kind {kind})")
    return kind


_KIND_WORDS = {
    "torchvision": "a torchvision ResNet",
    "hopenet": "a Hopenet ResNet (fc_yaw / fc_pitch / fc_roll)",
    "sixdrepnet": "a 6DRepNet (RepVGG layer0-4 + linear_reg)",
    "repvgg": "an ImageNet RepVGG (stage0-4 + linear)",
}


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


def detect_repvgg(state_dict, source: str) -> tuple[str, bool]:
    """``(variant, deploy)`` of a 6DRepNet state dict (``layer0..4``; the ImageNet file's ``stage*`` already renamed):
    the variant whose layout has exactly these blocks' kernel shapes (out, in / groups, 3, 3)."""
    deploy = any(".rbr_reparam." in k or k.startswith("layer0.rbr_reparam") for k in state_dict)
    leaf = "rbr_reparam.weight" if deploy else "rbr_dense.conv.weight"
    got = [tuple(state_dict[f"layer0.{leaf}"].shape)] if f"layer0.{leaf}" in state_dict else []
    for stage in range(1, 5):
        idx = sorted({int(m.group(1)) for k in state_dict if (m := re.match(rf"layer{stage}\.(\d+)\.", k))})
        got += [
            tuple(state_dict[f"layer{stage}.{i}.{leaf}"].shape) for i in idx if f"layer{stage}.{i}.{leaf}" in state_dict
        ]
    for variant in REPVGG_VARIANTS:
        if got == [(cout, cin // g, 3, 3) for _, cin, cout, _, g in repvgg_layout(variant)]:
            return variant, deploy
    raise WeightsImportError(
        f"{source}: a RepVGG of no known variant ({len(got)} blocks, first kernels {got[:2]}); known: "
        + ", ".join(REPVGG_VARIANTS)
    )


def _renamed_imagenet(state_dict: dict) -> dict:
    """An ImageNet RepVGG's ``stage0..4`` keys as 6DRepNet's ``layer0..4``."""
    return {re.sub(r"^stage(\d)\.", r"layer\1.", k): v for k, v in state_dict.items()}


def convert_state_dict(
    state_dict: dict[str, np.ndarray],
    *,
    kind: str = "auto",
    seed: int = 0,
    source: str = "state dict",
    head: str | None = None,
) -> ImportedWeights:
    """Map a torchvision / Hopenet / 6DRepNet / RepVGG state dict (prefix already stripped) onto the model,
    strictly. ``head``: the fresh head of a backbone import (torchvision: ``"bins"`` by default, an ImageNet
    RepVGG: ``"6d"``); a file with a head keeps its own."""
    kind = resolve_kind(state_dict, kind, source)
    if head is not None and head not in HEADS:
        raise ValueError(f"head must be one of {HEADS}, got {head!r}")
    if kind in REPVGG_KINDS:
        if kind == "repvgg":
            state_dict = _renamed_imagenet(state_dict)
        variant, deploy = detect_repvgg(state_dict, source)
        own = SIX_D if kind == "sixdrepnet" else None
        arch = Arch(variant, None, own or head or SIX_D, deploy)
    else:
        own = BINS if kind == "hopenet" else None
        arch = Arch(RESNET, detect_depth(state_dict, source), own or head or BINS)
    if own and head and head != own:
        raise WeightsImportError(f"{source}: has its own {own!r} head; --head {head} applies to backbone imports only")
    latent_dim, abstract_params, abstract_stats = _abstract_model(arch)
    initialised = list(arch.head_params) if own is None else []
    params, used_p, missing_p, bad_p = _take(state_dict, abstract_params, tuple(initialised), source)
    stats, used_s, missing_s, bad_s = _take(state_dict, abstract_stats, (), source)
    what = f"a {arch.describe()} ({kind})"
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
        params.update(fresh_heads(arch, seed))
    return ImportedWeights(arch, kind, params, stats, latent_dim, sorted(used), leftover, initialised)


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
    image_size: int,
) -> dict:
    """``model.json`` of an import: the keys of :func:`hpe_jax.training.train.model_meta` plus provenance (a
    RepVGG import: 6DRepNet's evaluation protocol, :data:`SIXDREPNET_EVAL`)."""
    return model_record(
        w.arch,
        image_size,
        angle_mode=w.angle_mode,
        eval_k=IMPORTED_EVAL_K,
        **(SIXDREPNET_EVAL if w.arch.is_repvgg else {}),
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
    image_size: int = PAPER_IMAGE_SIZE,
    head: str | None = None,
) -> dict:
    """Read, convert and export ``weights_file`` to ``out_dir``; returns the export's metadata.
    ``image_size`` is the input side the export records (a ResNet or RepVGG pools globally: any side >= 32
    runs); ``head``: a backbone import's fresh head."""
    weights_file, out_dir = Path(weights_file), Path(out_dir)
    _check_out_dir(out_dir)
    obj, used_reader = read_torch_file(weights_file, reader=reader)
    state_dict, prefix = extract_state_dict(obj, weights_file.name)
    weights = convert_state_dict(state_dict, kind=kind, seed=seed, source=weights_file.name, head=head)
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
            f"imported {Arch.of_meta(meta).describe()} ({src['kind']}) from {src['file']} "
            f"[sha256 {src['sha256'][:12]}, "
            f"reader {src['reader']}{', stripped ' + repr(src['stripped_prefix']) if src['stripped_prefix'] else ''}]",
            f"  tensors imported: {src['imported_tensors']}",
            f"  ignored keys ({len(ignored)}): {', '.join(shown) or 'none'}",
            f"  freshly initialised (seed {src['seed']}): {', '.join(src['initialised'])}"
            if src["initialised"]
            else "  freshly initialised: none",
            f"  angle_mode: {meta['angle_mode']}, image_size {meta['image_size']}, latent_dim {meta['latent_dim']}"
            + (f" (unused by a {meta['head']!r} head)" if meta.get("head") == SIX_D else ""),
            f"  evaluated as: {eval_words(meta)}",
            f"  export: {out_dir}",
        ]
    )


def eval_words(meta: dict) -> str:
    """How an export is cropped at evaluation, in words (``Hopenet's box of every pt2d entry (k = 0.2):
    Resize(256) + CenterCrop(224)``)."""
    box = "every pt2d entry" if meta.get("eval_box") == "all_pt2d" else "the face box"
    size = int(meta["image_size"])
    if meta.get("eval_geometry", "squash") == "keep_aspect":
        side = int(round(float(meta.get("eval_resize", 1.0)) * size))
        how = f"Resize({side}) + CenterCrop({size})"
    else:
        how = f"squashed to {size} px"
    form = ", the deploy (fused) form" if Arch.of_meta(meta).is_repvgg else ""
    return f"Hopenet's box of {box} (k = {meta.get('eval_k', 0.2):g}): {how}{form}"
