"""One input pipeline for every builder: decode, crop, resize, label, batch — deterministic and resumable.

A *source* is random access over examples in the shared feature layout (:mod:`hpe_jax.data.features`):
a built TFDS dataset read with ``tfds.data_source`` (no TensorFlow), or an in-memory list.

:class:`Loader` turns a source into numpy batches::

    {"image": uint8 [B, S, S, 3] RGB, "angles": float32 [B, 3] (yaw, pitch, roll, degrees),
     "valid": bool [B], "index": int64 [B], "id": object [B],
     optional "teacher_latent": float32 [B, D], optional "clean_image": uint8 [B, S, S, 3]}

Images stay uint8 until the jitted step normalises them (ImageNet mean/std) on the device: 4x less
to transfer. Order and augmentation are pure functions of (seed, epoch, example index), so resuming at
(epoch, step) reproduces the uninterrupted stream exactly. Evaluation pads the last batch (``valid``
False) so every batch has one shape and nothing recompiles.
"""

from __future__ import annotations

import collections
import concurrent.futures as futures
import dataclasses
import hashlib
import importlib
import os
from pathlib import Path
from typing import Callable, Iterator, Protocol, Sequence

import cv2
import numpy as np

from hpe_jax.data.crops import CropSpec, eval_crop, train_crop

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


class DataError(ValueError):
    """Bad or missing data: names the dataset, file or example."""


class Source(Protocol):
    name: str

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> dict: ...


@dataclasses.dataclass
class ArraySource:
    """In-memory examples (dicts in the shared layout) — for tests and small experiments."""

    examples: Sequence[dict]
    name: str = "in_memory"

    def __len__(self):
        return len(self.examples)

    def __getitem__(self, index):
        return self.examples[index]


@dataclasses.dataclass
class SubsetSource:
    """The first ``n`` examples of another source (presets that train on less data)."""

    base: Source
    n: int

    @property
    def name(self):
        return f"{self.base.name}[:{self.n}]"

    def __len__(self):
        return min(self.n, len(self.base))

    def __getitem__(self, index):
        if index >= len(self):
            raise IndexError(index)
        return self.base[index]


@dataclasses.dataclass
class ConcatSource:
    """Several sources one after another (e.g. occluded + clean training data)."""

    parts: Sequence[Source]

    def __post_init__(self):
        self._offsets = np.cumsum([0] + [len(p) for p in self.parts])

    @property
    def name(self):
        return "+".join(p.name for p in self.parts)

    def __len__(self):
        return int(self._offsets[-1])

    def __getitem__(self, index):
        if not 0 <= index < len(self):
            raise IndexError(index)
        k = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return self.parts[k][index - int(self._offsets[k])]


@dataclasses.dataclass
class TfdsSource:
    """A split of a built TFDS dataset, read through ``tfds.data_source`` (array_record, no TF)."""

    data_source: object
    name: str
    builder_info: dict

    def __len__(self):
        return len(self.data_source)

    def __getitem__(self, index):
        return self.data_source[int(index)]


# ---------------------------------------------------------------------------------------------------
# Datasets by name: "<builder>/<config>:<split>", e.g. "synthetic_heads/occluded:test".

SYNTHETIC_BUILDERS = ("synthetic_heads",)  # built on first use: no download needed


@dataclasses.dataclass(frozen=True)
class DatasetRef:
    builder: str
    config: str
    split: str

    @classmethod
    def parse(cls, spec: str) -> "DatasetRef":
        try:
            name, split = spec.split(":") if ":" in spec else (spec, "test")
            builder, config = name.split("/")
        except ValueError:
            raise DataError(f"dataset spec {spec!r} must look like 'builder/config:split', e.g. 'synthetic_heads/clean:test'") from None
        return cls(builder, config, split)

    @property
    def tfds_name(self) -> str:
        return f"{self.builder}/{self.config}"

    def __str__(self):
        return f"{self.builder}/{self.config}:{self.split}"


def builder_module(builder: str):
    try:
        return importlib.import_module(f"data_builders.{builder}.{builder}_dataset_builder")
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("data_builders"):
            raise DataError(f"unknown dataset builder {builder!r}: no module data_builders.{builder}") from None
        raise


def manual_dir_for(builder: str) -> Path | None:
    """Manual-download dir: ``$HPE_MANUAL_DIR/<builder>`` or ``~/tensorflow_datasets/downloads/manual/<builder>``."""
    roots = [os.environ.get("HPE_MANUAL_DIR"), str(Path.home() / "tensorflow_datasets" / "downloads" / "manual")]
    for r in roots:
        if r and (Path(r) / builder).exists():
            return Path(r) / builder
    return None


def ensure_built(ref: DatasetRef, data_dir, *, build: bool = True, manual_dir=None):
    """The TFDS builder of ``ref``, built into ``data_dir`` if it is not yet (synthetic: always possible)."""
    import tensorflow_datasets as tfds

    mod = builder_module(ref.builder)
    try:
        builder = mod.Builder(data_dir=str(data_dir), config=ref.config, file_format="array_record")
    except ValueError as e:
        raise DataError(f"{ref}: {e}") from None
    if builder.is_prepared() if hasattr(builder, "is_prepared") else Path(builder.data_dir).joinpath("dataset_info.json").exists():
        return builder
    if not build:
        raise DataError(f"{ref}: not built in {data_dir}")
    if ref.builder not in SYNTHETIC_BUILDERS:
        manual_dir = Path(manual_dir) if manual_dir else manual_dir_for(ref.builder)
        if manual_dir is None:
            instructions = getattr(mod.Builder, "MANUAL_DOWNLOAD_INSTRUCTIONS", "")
            raise DataError(
                f"{ref}: the dataset must be downloaded by hand and is not built in {data_dir}. "
                f"Put the files in $HPE_MANUAL_DIR/{ref.builder}/ (or ~/tensorflow_datasets/downloads/manual/"
                f"{ref.builder}/).\n{instructions.strip()}"
            )
        cfg = tfds.download.DownloadConfig(manual_dir=str(manual_dir))
    else:
        cfg = None
    builder.download_and_prepare(download_config=cfg)
    return builder


def open_source(spec: str | DatasetRef, data_dir=None, *, build: bool = True, max_examples: int | None = None) -> Source:
    """Open ``builder/config:split`` as a random-access source (building it first if needed)."""
    import tensorflow_datasets as tfds

    from hpe_jax.paths import default_data_dir

    ref = DatasetRef.parse(spec) if isinstance(spec, str) else spec
    data_dir = Path(data_dir) if data_dir else default_data_dir()
    builder = ensure_built(ref, data_dir, build=build)
    splits = builder.info.splits
    if ref.split not in splits:
        raise DataError(f"{ref}: no split {ref.split!r} (has {sorted(splits.keys())})")
    ds = tfds.data_source(ref.tfds_name, split=ref.split, data_dir=str(data_dir))
    info = {"name": builder.info.name, "config": ref.config, "version": str(builder.info.version), "split": ref.split}
    src: Source = TfdsSource(ds, str(ref), info)
    if max_examples is not None:
        src = SubsetSource(src, int(max_examples))
    return src


# ---------------------------------------------------------------------------------------------------
# Per-example processing.


def as_str(x) -> str:
    return x.decode() if isinstance(x, (bytes, np.bytes_)) else str(x)


def decode_image(data, where: str) -> np.ndarray:
    """Encoded bytes -> RGB uint8; a clear error naming the example when corrupt."""
    if isinstance(data, np.ndarray):
        if data.dtype == np.uint8 and data.ndim == 3:
            return data
        data = data.item()
    buf = np.frombuffer(bytes(data), np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise DataError(f"{where}: image bytes could not be decoded (corrupt or not PNG/JPEG)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def example_angles(rec) -> np.ndarray:
    return np.array([rec["yaw"], rec["pitch"], rec["roll"]], np.float32)


def example_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """Augmentation randomness of one example in one epoch (independent of batch layout and threads)."""
    return np.random.Generator(np.random.Philox(key=[seed & 0xFFFFFFFFFFFFFFFF, (epoch << 32) | index]))


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    if not shuffle:
        return np.arange(n)
    return np.random.default_rng([seed, epoch, 0x5EED]).permutation(n)


def stable_hash(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


class TeacherLookup(Protocol):
    """Teacher latents by example id (see :mod:`hpe_jax.teacher`)."""

    def lookup(self, ids: Sequence[str]) -> np.ndarray: ...


@dataclasses.dataclass
class Loader:
    """Batches from a source.

    train: random Hopenet crops, flips and shuffling; else fixed evaluation crops in source order.
    drop_remainder: training drops the last partial batch (fixed steps per epoch); evaluation pads it.
    teacher: optional :class:`TeacherLookup`; adds ``teacher_latent`` (looked up by id).
    clean_twin: optional source holding the clean twins (same ids); adds ``clean_image`` with the very
        same crop and flip as ``image`` (the online-teacher mode).
    """

    source: Source
    batch_size: int
    crop: CropSpec
    train: bool
    seed: int = 0
    num_threads: int = 0  # 0: os.cpu_count()
    prefetch: int = 2
    teacher: TeacherLookup | None = None
    clean_twin: Source | None = None

    def __post_init__(self):
        if self.batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        n = len(self.source)
        if n == 0:
            raise DataError(f"{self.source.name}: no examples")
        if self.train and n < self.batch_size:
            raise DataError(f"{self.source.name}: {n} examples is fewer than one batch of {self.batch_size}")
        self._twin_index = None
        if self.clean_twin is not None:
            self._twin_index = {as_str(self.clean_twin[i]["id"]): i for i in range(len(self.clean_twin))}

    @property
    def steps_per_epoch(self) -> int:
        n = len(self.source)
        return n // self.batch_size if self.train else -(-n // self.batch_size)

    def _process(self, index: int, epoch: int):
        rec = self.source[index]
        ex_id = as_str(rec["id"])
        where = f"{self.source.name} example {ex_id!r}"
        image = decode_image(rec["image"], where)
        angles = example_angles(rec)
        box = np.asarray(rec["face_box"], np.float64)
        out = {"id": ex_id, "index": index}
        if self.train:
            rng = example_rng(self.seed, epoch, index)
            state = rng.bit_generator.state
            out["image"], out["angles"] = train_crop(image, box, angles, rng, self.crop)
            if self._twin_index is not None:
                twin = self._twin(ex_id, where)
                rng.bit_generator.state = state  # the very same crop, flip and blur
                out["clean_image"], _ = train_crop(decode_image(twin["image"], where), box, angles, rng, self.crop)
        else:
            out["image"], out["angles"] = eval_crop(image, box, self.crop), angles
            if self._twin_index is not None:
                out["clean_image"] = eval_crop(decode_image(self._twin(ex_id, where)["image"], where), box, self.crop)
        return out

    def _twin(self, ex_id, where):
        try:
            return self.clean_twin[self._twin_index[ex_id]]
        except KeyError:
            raise DataError(f"{where}: no clean twin with this id in {self.clean_twin.name}") from None

    def _collate(self, items: list[dict], indices: np.ndarray) -> dict:
        b = self.batch_size
        s = self.crop.image_size
        n = len(items)
        batch = {
            "image": np.zeros((b, s, s, 3), np.uint8),
            "angles": np.zeros((b, 3), np.float32),
            "valid": np.zeros((b,), bool),
            "index": np.full((b,), -1, np.int64),
            "id": np.array([it["id"] for it in items] + [""] * (b - n), dtype=object),
        }
        batch["image"][:n] = np.stack([it["image"] for it in items])
        batch["angles"][:n] = np.stack([it["angles"] for it in items])
        batch["valid"][:n] = True
        batch["index"][:n] = indices
        if "clean_image" in items[0]:
            batch["clean_image"] = np.zeros_like(batch["image"])
            batch["clean_image"][:n] = np.stack([it["clean_image"] for it in items])
        if self.teacher is not None:
            lat = self.teacher.lookup(list(batch["id"][:n]))
            batch["teacher_latent"] = np.zeros((b, lat.shape[1]), np.float32)
            batch["teacher_latent"][:n] = lat
        return batch

    def epoch(self, epoch: int = 0, start_step: int = 0) -> Iterator[dict]:
        """Batches of one epoch, starting at batch ``start_step`` (for exact resume)."""
        order = epoch_order(len(self.source), self.seed, epoch, shuffle=self.train)
        steps = self.steps_per_epoch
        chunks = [order[i * self.batch_size : (i + 1) * self.batch_size] for i in range(start_step, steps)]
        workers = self.num_threads or os.cpu_count() or 1
        # One image per loader thread: OpenCV's own pool on top would only oversubscribe the cores the
        # train step needs (process-wide; e2e/model 1.03 vs 0.89 with its default pool, one pair of runs
        # under load ~18, so within noise but not slower).
        cv2.setNumThreads(0)
        # Threads: decoding and warping release the GIL in OpenCV.
        with futures.ThreadPoolExecutor(workers) as pool:
            pending: collections.deque = collections.deque()

            def submit(chunk):
                return chunk, [pool.submit(self._process, int(i), epoch) for i in chunk]

            it = iter(chunks)
            for chunk in it:
                pending.append(submit(chunk))
                if len(pending) > self.prefetch:
                    break
            while pending:
                chunk, fs = pending.popleft()
                items = [f.result() for f in fs]
                nxt = next(it, None)
                if nxt is not None:
                    pending.append(submit(nxt))
                yield self._collate(items, chunk)

    def __iter__(self):
        return self.epoch(0)


def normalize_images(images_uint8, dtype=None):
    """uint8 RGB -> float ImageNet-normalised (works on numpy and jax arrays; used inside jit)."""
    import jax.numpy as jnp

    x = jnp.asarray(images_uint8).astype(jnp.float32) / 255.0
    x = (x - IMAGENET_MEAN) / IMAGENET_STD
    return x if dtype is None else x.astype(dtype)


def materialize(source: Source, limit: int | None = None) -> list[dict]:
    """Read examples into memory (small sources only)."""
    n = len(source) if limit is None else min(limit, len(source))
    return [source[i] for i in range(n)]


def encode_png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise DataError("PNG encoding failed")
    return buf.tobytes()


def make_in_memory_examples(images: Sequence[np.ndarray], angles: np.ndarray, boxes=None, ids=None) -> list[dict]:
    """Examples in the shared layout from arrays (tests and in-memory training)."""
    from hpe_jax.data.features import make_example

    out = []
    for i, img in enumerate(images):
        h, w = img.shape[:2]
        box = boxes[i] if boxes is not None else (0.25 * w, 0.35 * h, 0.75 * w, 0.9 * h)
        out.append(
            make_example(
                id=ids[i] if ids is not None else f"ex{i:06d}",
                image=encode_png(img),
                yaw=float(angles[i][0]), pitch=float(angles[i][1]), roll=float(angles[i][2]),
                face_box=box,
            )
        )
    return out


__all__ = [
    "ArraySource", "SubsetSource", "ConcatSource", "TfdsSource", "DatasetRef", "Loader", "CropSpec", "DataError",
    "open_source", "ensure_built", "normalize_images", "decode_image", "make_in_memory_examples",
    "IMAGENET_MEAN", "IMAGENET_STD", "Callable",
]
