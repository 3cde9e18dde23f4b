"""synthetic_heads: procedural heads with exact poses, clean / occluded / spoon severity levels.

Configs (all share ids and base renderings; occluded = clean image + pasted occluder):

- ``clean``: no occluder (``occluded_fraction`` 0, ``occluder`` '').
- ``occluded``: one cut-out of the default synthetic occluder library (all six kinds) per image,
  scale 0.5-0.9 of the face box, placed over eyes/nose/mouth, rotated +-60 deg.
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
from pathlib import Path

import tensorflow_datasets as tfds

from hpe_jax.data.features import make_example, tfds_features
from hpe_jax.data.images import encode_png
from hpe_jax.data.sources import PoseConfig, paste_occluder
from hpe_jax.occlusion.superimpose import SPOON_LEVEL_SCALES
from hpe_jax.synthetic.occluder_library import LIBRARY_NAME, default_library
from hpe_jax.synthetic.world import render_example

WORLD_SEED = 0
OCCLUSION_SEED = 1
LARGE_SIZES = {"train": 30000, "test": 3000}
SMOKE_SIZES = {"train": 256, "test": 96}


@dataclasses.dataclass(kw_only=True)
class SyntheticHeadsConfig(PoseConfig):
    """:class:`~hpe_jax.data.sources.PoseConfig` (``occlusion``: "none" | "mixed" | "spoon") plus split
    sizes. The occluders always come from the default library stored next to the built data
    (``occluder_library`` is not read)."""

    seed: int = OCCLUSION_SEED
    sizes: dict | None = None  # None: Builder.SPLIT_SIZES at build time


def _configs():
    cfgs = [
        SyntheticHeadsConfig(name="clean", description="No occluder."),
        SyntheticHeadsConfig(name="occluded", occlusion="mixed", description="One occluder of any kind per image."),
    ]
    for k, s in enumerate(SPOON_LEVEL_SCALES, start=1):
        cfgs.append(SyntheticHeadsConfig(name=f"spoon_level_{k}", occlusion="spoon", spoon_level=k,
                                         description=f"Spoon at {s} x the face box's longer side."))
    # Seconds to build: the `smoke` preset (tests, CI) uses these.
    cfgs += [dataclasses.replace(c, name=f"{c.name}_smoke", sizes=SMOKE_SIZES, description=f"{c.description} (smoke size)")
             for c in list(cfgs)]
    cfgs.append(SyntheticHeadsConfig(name="clean_large", sizes=LARGE_SIZES, description="clean, larger (GPU)."))
    cfgs.append(SyntheticHeadsConfig(name="occluded_large", occlusion="mixed", sizes=LARGE_SIZES,
                                     description="occluded, larger (GPU)."))
    return cfgs


class Builder(tfds.core.GeneratorBasedBuilder):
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
        cfg = self.builder_config
        for index in range(n):
            ex = render_example(WORLD_SEED, split, index, self.IMAGE_SIZE)
            r = ex.rendering
            image, frac, name = r.image, 0.0, ""
            if cfg.occluded:
                res = paste_occluder(r.image, r.face_box, ex.id, cfg, library, face_mask=r.face_mask)
                image, frac, name = res.image, res.occluded_fraction, res.occluder_name
            yaw, pitch, roll = r.pose
            yield index, make_example(
                id=ex.id, image=encode_png(image), yaw=yaw, pitch=pitch, roll=roll, face_box=r.face_box,
                landmarks=r.landmarks, occluded_fraction=frac, occluder=name,
            )
