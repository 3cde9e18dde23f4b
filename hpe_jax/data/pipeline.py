"""One input pipeline for every builder: decode, crop, resize, label, batch — deterministic and resumable.

A *source* is random access over examples in the shared feature layout (:mod:`hpe_jax.data.features`):
a built TFDS dataset read with ``tfds.data_source`` (no TensorFlow; opened by name through
:mod:`hpe_jax.data.datasets`), or an in-memory list.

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
import os
from typing import Callable, Iterator, Protocol, Sequence

import cv2
import numpy as np

from hpe_jax.data.crops import CropSpec, eval_crop, eval_spec_for, train_crop
from hpe_jax.data.errors import DataError
from hpe_jax.data.images import decode_image

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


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


# ---------------------------------------------------------------------------------------------------
# Per-example processing.


def as_str(x) -> str:
    return x.decode() if isinstance(x, (bytes, np.bytes_)) else str(x)


def example_angles(rec) -> np.ndarray:
    return np.array([rec["yaw"], rec["pitch"], rec["roll"]], np.float32)


def example_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """Augmentation randomness of one example in one epoch (independent of batch layout and threads)."""
    return np.random.Generator(np.random.Philox(key=[seed & 0xFFFFFFFFFFFFFFFF, (epoch << 32) | index]))


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    if not shuffle:
        return np.arange(n)
    return np.random.default_rng([seed, epoch, 0x5EED]).permutation(n)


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
        self._eval_crop = eval_spec_for(self.source.name, self.crop)  # BIWI: Hopenet's BIWI rule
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
            out["image"], out["angles"] = eval_crop(image, box, self._eval_crop), angles
            if self._twin_index is not None:
                out["clean_image"] = eval_crop(decode_image(self._twin(ex_id, where)["image"], where), box, self._eval_crop)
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


__all__ = [
    "ArraySource", "SubsetSource", "ConcatSource", "Loader", "CropSpec", "DataError",
    "normalize_images", "IMAGENET_MEAN", "IMAGENET_STD",
]
