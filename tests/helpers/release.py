"""Build helpers for the builder tests (colocated in data_builders/ and tests/test_real_data.py): test support,
not shipped in a package. Fabricated official OcclusionHPE trees: :mod:`benchmarks.official_tree` (shipped:
benchmarks.reproduce builds one too)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds


def load_dummy_generator(dummy_dir: Path, name: str):
    """Import ``<dummy_dir>/make_dummy_data.py`` (it is a script, not a package module)."""
    spec = importlib.util.spec_from_file_location(name, Path(dummy_dir) / "make_dummy_data.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


def tiny_library(path: Path) -> Path:
    """A two-occluder library (a 'spoon' and a 'cup' blob), so occluded builds need no default library."""
    from hpe_jax.occlusion.library import Occluder, write_library

    spoon = np.zeros((12, 30, 4), np.uint8)
    spoon[3:9, :, :3], spoon[3:9, :, 3] = (180, 180, 190), 255
    cup = np.zeros((20, 16, 4), np.uint8)
    cup[2:18, 2:14, :3], cup[2:18, 2:14, 3] = (200, 30, 30), 255
    return write_library(path, [Occluder("spoon_0", "spoon", spoon), Occluder("cup_0", "cup", cup)])


def build_and_read(builder_cls, data_dir, config, manual_dir, occluder_library=None) -> dict[str, list[dict]]:
    """Build ``config`` (a name or a ``PoseConfig``) of ``builder_cls`` from ``manual_dir`` into
    ``data_dir`` (array_record), pasting from ``occluder_library`` (a dir; None: the synthetic default), and
    read every split back with ``tfds.data_source``: ``{split: [example, ...]}`` sorted by id (ids and
    occluder names as str)."""
    library = {"occluder_library": str(occluder_library)} if occluder_library else {}
    builder = builder_cls(data_dir=str(data_dir), config=config, file_format="array_record", **library)
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=str(manual_dir)))
    name = config if isinstance(config, str) else config.name
    sources_by_split = tfds.data_source(f"{builder.name}/{name}", data_dir=str(data_dir))
    out = {}
    for split, source in sources_by_split.items():
        examples = [dict(source[i]) for i in range(len(source))]
        for ex in examples:
            ex["id"] = ex["id"].decode() if isinstance(ex["id"], bytes) else ex["id"]
            ex["occluder"] = ex["occluder"].decode() if isinstance(ex["occluder"], bytes) else ex["occluder"]
        out[split] = sorted(examples, key=lambda e: e["id"])
    return out
