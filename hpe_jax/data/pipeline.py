"""One input pipeline for every builder: decode, crop, resize, label, batch — deterministic and resumable.

A *source* is random access over examples in the shared feature layout (:mod:`hpe_jax.data.features`):
a built TFDS dataset read with ``tfds.data_source`` (no TensorFlow; opened by name through
:mod:`hpe_jax.builds.datasets`), or an in-memory list.

:class:`Loader` turns a source into numpy batches::

    {"image": uint8 [B, S, S, 3] RGB, "angles": float32 [B, 3] (yaw, pitch, roll, degrees),
     "valid": bool [B], "index": int64 [B], "id": object [B], "flipped": bool [B],
     optional "teacher_latent": float32 [B, D], optional "clean_image": uint8 [B, S, S, 3]}

Details: docs/internals.md, ``hpe_jax.data.pipeline``.
"""

from __future__ import annotations

import collections
import concurrent.futures as futures
import dataclasses
import functools
import os
from collections.abc import Iterator, Sequence
from typing import Protocol

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from hpe_jax.data.crop_spec import CropSpec
from hpe_jax.data.crops import apply_train_crop, draw_train_crop, eval_crop, eval_spec_for, train_spec_for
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
    """The ``n`` examples of another source from ``start`` on (presets that train on less data, a
    held-out validation tail)."""

    base: Source
    n: int
    start: int = 0

    @property
    def name(self):
        return f"{self.base.name}[{self.start or ''}:{self.start + self.n}]"

    def __len__(self):
        return max(0, min(self.n, len(self.base) - self.start))

    def __getitem__(self, index):
        if not 0 <= index < len(self):
            raise IndexError(index)
        return self.base[self.start + index]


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


def epoch_plan(
    n: int, batch_size: int, seed: int, epoch: int, *, train: bool, start_step: int = 0, shard: tuple[int, int] = (0, 1)
) -> np.ndarray:
    """Example indices of one host's batches of one epoch: int64 ``[steps - start_step, batch_size // count]``.

    Global batch ``k`` is ``epoch_order(...)[k * batch_size : (k + 1) * batch_size]`` whatever the number of
    hosts; host ``p`` of ``count`` takes its ``p``-th contiguous part. Training drops the last partial
    batch; evaluation pads it with ``-1`` (padding rows, ``valid`` False).
    """
    p, count = shard
    if batch_size % count:
        raise ValueError(f"batch_size {batch_size} is not divisible by the {count} processes")
    steps = n // batch_size if train else -(-n // batch_size)
    plan = np.full(steps * batch_size, -1, np.int64)
    used = min(n, steps * batch_size)
    plan[:used] = epoch_order(n, seed, epoch, shuffle=train)[:used]
    return plan.reshape(steps, count, batch_size // count)[start_step:, p]


def batch_for(batch_size: int, n: int, multiple: int = 1) -> int:
    """The evaluation batch of a set of ``n`` examples: ``batch_size``, or fewer rows (a multiple of
    ``multiple``, the devices) when the whole set fits in one batch, so that a small set is not padded to
    a large batch and evaluated ``batch_size / n`` times over."""
    whole = -(-max(n, 1) // multiple) * multiple
    return min(batch_size, whole)


def default_workers() -> int:
    """The CPUs this process may use (its affinity mask, as SLURM and containers set it), not the host's count."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS
        return os.cpu_count() or 1


def host_shard() -> tuple[int, int]:
    """(``jax.process_index()``, ``jax.process_count()``): (0, 1) unless under ``jax.distributed``."""
    return jax.process_index(), jax.process_count()


class TeacherLookup(Protocol):
    """Teacher latents by example id, of the unflipped or the mirrored crop (see :mod:`hpe_jax.training.teacher`)."""

    def lookup(self, ids: Sequence[str], flipped: Sequence[bool] | None = None) -> np.ndarray: ...


BACKENDS = ("threads", "grain")
_PAD = {"pad": True}  # a padding slot of an evaluation batch


@dataclasses.dataclass
class Loader:
    """Batches from a source.

    train: random Hopenet crops, flips and shuffling; else fixed evaluation crops in source order.
    crop: the crop; the dataset's rule may change it (:func:`~hpe_jax.data.crops.eval_spec_for`,
        :func:`~hpe_jax.data.crops.train_spec_for`: BIWI's box, the official sets' whole image).
    drop_remainder: training drops the last partial batch (fixed steps per epoch); evaluation pads it.
    teacher: optional :class:`TeacherLookup`; adds ``teacher_latent`` (looked up by id).
    clean_twin: optional source holding the clean twins (same ids); adds ``clean_image`` with the very
        same crop and flip as ``image`` (the online-teacher mode).
    backend: ``"threads"`` or ``"grain"`` (same batches; see the module docstring).
    num_threads: decoding threads (0: :func:`default_workers`); num_processes: grain worker processes
        (0: none; each runs one thread; they are spawned, so a script needs ``if __name__ == "__main__"``).
    shard: (process index, process count): batches hold this host's ``batch_size / count`` rows of
        each global batch. The training loop passes :func:`host_shard`; the default reads everything
        (tools such as the teacher store want the whole set on every host).
    """

    source: Source
    batch_size: int
    crop: CropSpec
    train: bool
    seed: int = 0
    num_threads: int = 0
    prefetch: int = 2
    teacher: TeacherLookup | None = None
    clean_twin: Source | None = None
    backend: str = "threads"
    num_processes: int = 0
    shard: tuple[int, int] = (0, 1)

    def __post_init__(self):
        if self.batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.num_processes and self.backend != "grain":
            raise ValueError("num_processes needs backend='grain'")
        n = len(self.source)
        if n == 0:
            raise DataError(f"{self.source.name}: no examples")
        if self.train and n < self.batch_size:
            raise DataError(f"{self.source.name}: {n} examples is fewer than one batch of {self.batch_size}")
        # The dataset's rules: BIWI's box, the official pre-cropped sets' whole-image transforms.
        self._eval_crop = eval_spec_for(self.source.name, self.crop)
        self._train_crop = train_spec_for(self.source.name, self.crop)
        self._twin_index = None
        if self.clean_twin is not None:
            self._twin_index = {as_str(self.clean_twin[i]["id"]): i for i in range(len(self.clean_twin))}

    @property
    def eval_spec(self) -> CropSpec:
        """The crop evaluation batches are made with (``crop`` with the dataset's rule)."""
        return self._eval_crop

    @property
    def train_spec(self) -> CropSpec:
        """The crop training batches are made with (``crop`` with the dataset's rule)."""
        return self._train_crop

    @property
    def steps_per_epoch(self) -> int:
        n = len(self.source)
        return n // self.batch_size if self.train else -(-n // self.batch_size)

    def _process(self, index: int, epoch: int):
        index = int(index)
        if index < 0:
            return _PAD
        rec = self.source[index]
        ex_id = as_str(rec["id"])
        where = f"{self.source.name} example {ex_id!r}"
        image = decode_image(rec["image"], where)
        angles = example_angles(rec)
        box = np.asarray(rec["face_box"], np.float64)
        out = {"id": ex_id, "index": index}
        if self.train:
            draw = draw_train_crop(example_rng(self.seed, epoch, index), self._train_crop)
            out["image"], out["angles"] = apply_train_crop(image, box, angles, draw, self._train_crop)
            out["flipped"] = draw.flip
            if self._twin_index is not None:  # the very same crop, flip and blur
                twin = decode_image(self._twin(ex_id, where)["image"], where)
                out["clean_image"], _ = apply_train_crop(twin, box, angles, draw, self._train_crop)
        else:
            out["image"], out["angles"] = eval_crop(image, box, self._eval_crop), angles
            out["flipped"] = False
            if self._twin_index is not None:
                out["clean_image"] = eval_crop(
                    decode_image(self._twin(ex_id, where)["image"], where), box, self._eval_crop
                )
        return out

    def _twin(self, ex_id, where):
        try:
            return self.clean_twin[self._twin_index[ex_id]]
        except KeyError:
            raise DataError(f"{where}: no clean twin with this id in {self.clean_twin.name}") from None

    def _collate(self, slots: Sequence[dict]) -> dict:
        """One batch of ``len(slots)`` rows; padding slots (and rows past the items) have ``valid`` False."""
        items = [it for it in slots if "pad" not in it]
        b, n, s = len(slots), len(items), self.crop.image_size
        batch = {
            "image": np.zeros((b, s, s, 3), np.uint8),
            "angles": np.zeros((b, 3), np.float32),
            "valid": np.zeros((b,), bool),
            "index": np.full((b,), -1, np.int64),
            "id": np.array([it["id"] for it in items] + [""] * (b - n), dtype=object),
            "flipped": np.zeros((b,), bool),
        }
        if self.clean_twin is not None:
            batch["clean_image"] = np.zeros_like(batch["image"])
        if n:
            batch["image"][:n] = np.stack([it["image"] for it in items])
            batch["angles"][:n] = np.stack([it["angles"] for it in items])
            batch["valid"][:n] = True
            batch["index"][:n] = [it["index"] for it in items]
            batch["flipped"][:n] = [it["flipped"] for it in items]
            if self.clean_twin is not None:
                batch["clean_image"][:n] = np.stack([it["clean_image"] for it in items])
        if self.teacher is not None:
            # The latent of the crop the student sees: a mirrored crop gets the mirrored row.
            lat = self.teacher.lookup(list(batch["id"][:n]), flipped=batch["flipped"][:n])
            batch["teacher_latent"] = np.zeros((b, lat.shape[1]), np.float32)
            batch["teacher_latent"][:n] = lat
        return batch

    def plan(self, epoch: int = 0, start_step: int = 0) -> np.ndarray:
        """This host's example indices of the batches of ``epoch`` from ``start_step`` (:func:`epoch_plan`)."""
        return epoch_plan(
            len(self.source),
            self.batch_size,
            self.seed,
            epoch,
            train=self.train,
            start_step=start_step,
            shard=self.shard,
        )

    def epoch(self, epoch: int = 0, start_step: int = 0) -> Iterator[dict]:
        """Batches of one epoch, starting at batch ``start_step`` (for exact resume)."""
        plan = self.plan(epoch, start_step)
        workers = self.num_threads or default_workers()
        if self.backend == "grain":
            return self._grain_epoch(plan, epoch, workers)
        return self._threads_epoch(plan, epoch, workers)

    def _threads_epoch(self, plan: np.ndarray, epoch: int, workers: int) -> Iterator[dict]:
        # One image per loader thread: OpenCV's own pool on top would only oversubscribe the cores the
        # train step needs (process-wide; e2e/model 1.03 vs 0.89 with its default pool, one pair of runs
        # under load ~18, so within noise but not slower).
        cv2.setNumThreads(0)
        # Threads: decoding and warping release the GIL in OpenCV.
        with futures.ThreadPoolExecutor(workers) as pool:
            pending: collections.deque = collections.deque()

            def submit(row):
                return [pool.submit(self._process, i, epoch) for i in row]

            rows = iter(plan)
            for row in rows:
                pending.append(submit(row))
                if len(pending) > self.prefetch:
                    break
            while pending:
                items = [f.result() for f in pending.popleft()]
                nxt = next(rows, None)
                if nxt is not None:
                    pending.append(submit(nxt))
                yield self._collate(items)

    def _grain_epoch(self, plan: np.ndarray, epoch: int, workers: int) -> Iterator[dict]:
        import grain  # here: its import takes ~3 s, and only this backend needs it (benchmarks/reproduce.py)

        # The plan's order, not MapDataset.shuffle's: the two backends then give identical batches. One
        # grain element is one batch (a row of the plan): a per-example map followed by MapDataset.batch
        # measured 2x slower here on 2 cores (benchmarks/input_pipeline.py).
        ds = grain.MapDataset.source(plan).map(functools.partial(self._batch, epoch=epoch))
        if self.num_processes:
            read = grain.ReadOptions(num_threads=1, prefetch_buffer_size=self.prefetch)
            it = ds.to_iter_dataset(read).mp_prefetch(
                grain.MultiprocessingOptions(num_workers=self.num_processes, per_worker_buffer_size=self.prefetch)
            )
        else:
            it = ds.to_iter_dataset(
                grain.ReadOptions(num_threads=workers, prefetch_buffer_size=workers + self.prefetch)
            )
        iterator = iter(it)
        try:
            yield from iterator
        finally:
            if hasattr(iterator, "close"):
                iterator.close()

    def _batch(self, row: np.ndarray, epoch: int) -> dict:
        return self._collate([self._process(i, epoch) for i in row])

    def __iter__(self):
        return self.epoch(0)


def normalize_images(images_uint8, dtype=None):
    """uint8 RGB -> float ImageNet-normalised (works on numpy and jax arrays; used inside jit)."""
    x = jnp.asarray(images_uint8).astype(jnp.float32) / 255.0
    x = (x - IMAGENET_MEAN) / IMAGENET_STD
    return x if dtype is None else x.astype(dtype)


__all__ = [
    "ArraySource",
    "SubsetSource",
    "ConcatSource",
    "Loader",
    "CropSpec",
    "DataError",
    "normalize_images",
    "epoch_plan",
    "default_workers",
    "host_shard",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
]
