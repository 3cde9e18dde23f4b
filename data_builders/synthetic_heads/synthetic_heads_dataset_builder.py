"""synthetic_heads: procedural heads with exact poses, clean / occluded / spoon severity levels.

Configs (all share ids and base renderings; occluded = clean image + pasted occluder):

- ``clean``: no occluder (``occluded_fraction`` 0, ``occluder`` '').
- ``occluded``: one cut-out of the default synthetic occluder library (all six kinds) per image,
  scale 0.5-0.9 of the face box, placed over eyes/nose/mouth, rotated +-60 deg.
- ``occluded_heavy``: the same occluders, larger (1.0-1.4 of the face box); its clean twin is ``clean``.
- ``spoon_level_1`` .. ``spoon_level_6``: a spoon at ``SPOON_LEVEL_SCALES[k-1]`` (severity study).
- ``clean_large``, ``occluded_large``: the same with ``LARGE_SIZES`` examples, for GPU runs.
- ``<any of the above but large>_smoke``: the same with ``SMOKE_SIZES`` (256 / 96) examples, for tests.

Splits ``train`` / ``test`` have disjoint identity pools. Sizes of the standard configs come from
``Builder.SPLIT_SIZES`` (3000 / 600, read at build time, so tests can shrink them). Images: 96x96 PNG
(lossless), face box = bounding box of the rendered face mask, 7 landmarks
(``hpe_jax.synthetic.head.LANDMARK_NAMES``). Building needs no TensorFlow; the same version gives
byte-identical array_record files.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds

from data_builders import common
from data_builders.common import PoseConfig, paste_occluder
from hpe_jax.data.features import make_example, tfds_features
from hpe_jax.data.images import decode_image, encode_png
from hpe_jax.occlusion.default_library import LIBRARY_NAME, default_library
from hpe_jax.occlusion.superimpose import SPOON_LEVEL_SCALES
from hpe_jax.synthetic.world import render_example

WORLD_SEED = 0
OCCLUSION_SEED = 1
LARGE_SIZES = {"train": 30000, "test": 3000}
SMOKE_SIZES = {"train": 256, "test": 96}
HEAVY_SCALE_RANGE = (1.0, 1.4)  # occluded_heavy: occluders 1-1.4 x the face box (occluded: 0.5-0.9)
RENDER_CACHE_SIZE = 4096  # base renderings kept per process (~40 KB each): the standard 3000 + 600 fit


@dataclasses.dataclass(frozen=True)
class BaseRendering:
    """What every config of one example shares, compact: the clean PNG and the packed face mask."""

    id: str
    png: bytes
    face_mask_bits: np.ndarray
    shape: tuple
    face_box: np.ndarray
    landmarks: np.ndarray
    pose: tuple

    def image(self) -> np.ndarray:
        return decode_image(self.png, self.id)

    def face_mask(self) -> np.ndarray:
        return np.unpackbits(self.face_mask_bits, count=self.shape[0] * self.shape[1]).reshape(self.shape).astype(bool)


@functools.lru_cache(maxsize=RENDER_CACHE_SIZE)
def base_rendering(split: str, index: int, size: int) -> BaseRendering:
    """Rendered once per process: the clean, occluded and spoon configs (built one after the other by a
    sweep) paste onto the same base images, and rendering is most of a build's time."""
    r = render_example(WORLD_SEED, split, index, size)
    ren = r.rendering
    return BaseRendering(
        r.id,
        encode_png(ren.image),
        np.packbits(ren.face_mask),
        ren.face_mask.shape,
        ren.face_box,
        ren.landmarks,
        ren.pose,
    )


@dataclasses.dataclass(kw_only=True)
class SyntheticHeadsConfig(PoseConfig):
    """:class:`~data_builders.common.PoseConfig` (``occlusion``: "none" | "mixed" | "spoon") plus split
    sizes. The occluders always come from the default library stored next to the built data
    (``occluder_library`` is not read)."""

    seed: int = OCCLUSION_SEED
    sizes: dict | None = None  # None: Builder.SPLIT_SIZES at build time


def _configs():
    cfgs = [
        SyntheticHeadsConfig(name="clean", description="No occluder."),
        SyntheticHeadsConfig(name="occluded", occlusion="mixed", description="One occluder of any kind per image."),
        SyntheticHeadsConfig(
            name="occluded_heavy",
            occlusion="mixed",
            scale_range=HEAVY_SCALE_RANGE,
            description="One occluder of any kind per image, larger: "
            f"{HEAVY_SCALE_RANGE[0]}-{HEAVY_SCALE_RANGE[1]} of the face box.",
        ),
    ]
    for k, s in enumerate(SPOON_LEVEL_SCALES, start=1):
        cfgs.append(
            SyntheticHeadsConfig(
                name=f"spoon_level_{k}",
                occlusion="spoon",
                spoon_level=k,
                description=f"Spoon at {s} x the face box's longer side.",
            )
        )
    # Seconds to build: the `smoke` preset (tests, CI) uses these.
    cfgs += [
        dataclasses.replace(c, name=f"{c.name}_smoke", sizes=SMOKE_SIZES, description=f"{c.description} (smoke size)")
        for c in list(cfgs)
    ]
    cfgs.append(SyntheticHeadsConfig(name="clean_large", sizes=LARGE_SIZES, description="clean, larger (GPU)."))
    cfgs.append(
        SyntheticHeadsConfig(
            name="occluded_large", occlusion="mixed", sizes=LARGE_SIZES, description="occluded, larger (GPU)."
        )
    )
    return cfgs


class Builder(common.QuietBuild, tfds.core.GeneratorBasedBuilder):
    """Synthetic heads with exact AFLW2000-convention poses."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "First release."}
    BUILDER_CONFIGS = _configs()
    SPLIT_SIZES = {"train": 3000, "test": 600}
    IMAGE_SIZE = 96

    def _info(self) -> tfds.core.DatasetInfo:
        return self.dataset_info_from_configs(
            features=tfds_features(),
            supervised_keys=None,
            homepage="https://example.invalid/hpe_jax",  # generated locally, nothing to download
        )

    # TFDS prints "Downloading and preparing dataset Unknown size ..." and "... downloaded and prepared"
    # for every build; nothing is downloaded here, so the build says nothing (the sweeps report stages).
    def _log_download_bytes(self) -> None:
        logging.info("building %s/%s: rendered locally, nothing to download", self.name, self.builder_config.name)

    def _log_download_done(self) -> None:
        logging.info("built %s/%s in %s", self.name, self.builder_config.name, self.data_dir)

    def _split_sizes(self) -> dict:
        return dict(self.builder_config.sizes or self.SPLIT_SIZES)

    def _library(self):
        # Next to the built datasets, so a data dir is self-contained.
        return default_library(Path(self._data_dir_root) / "occluders" / LIBRARY_NAME)

    def _split_generators(self, dl_manager):
        del dl_manager
        library = self._library() if self.builder_config.occluded else None
        sizes = self._split_sizes()
        return {split: self._generate_examples(split, sizes[split], library) for split in ("train", "test")}

    def _generate_examples(self, split: str, n: int, library):
        for index in range(n):
            yield index, self.example(split, index, library)

    def example(self, split: str, index: int, library) -> dict:
        """Example ``index`` of ``split`` (what the build writes under key ``index``), rendered alone."""
        cfg = self.builder_config
        base = base_rendering(split, index, self.IMAGE_SIZE)
        png, frac, name = base.png, 0.0, ""
        if cfg.occluded:
            res = paste_occluder(base.image(), base.face_box, base.id, cfg, library, face_mask=base.face_mask())
            png, frac, name = encode_png(res.image), res.occluded_fraction, res.occluder_name
        yaw, pitch, roll = base.pose
        return make_example(
            id=base.id,
            image=png,
            yaw=yaw,
            pitch=pitch,
            roll=roll,
            face_box=base.face_box,
            landmarks=base.landmarks,
            occluded_fraction=frac,
            occluder=name,
        )
