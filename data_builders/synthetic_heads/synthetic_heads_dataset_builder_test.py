"""Tiny builds of synthetic_heads (16 train / 8 test): features, shared ids, occlusion, determinism."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import tensorflow_datasets as tfds

from data_builders.synthetic_heads import synthetic_heads_dataset_builder as shb
from hpe_jax.data.features import FEATURE_KEYS
from hpe_jax.occlusion import default_library as occluder_library


@pytest.fixture()
def tiny(monkeypatch):
    monkeypatch.setattr(shb.Builder, "SPLIT_SIZES", {"train": 16, "test": 8})
    monkeypatch.setattr(occluder_library, "RECORDINGS_PER_KIND", 1)
    monkeypatch.setattr(occluder_library, "FRAMES_PER_RECORDING", 3)


def _build(data_dir, config):
    shb.Builder(data_dir=str(data_dir), file_format="array_record", config=config).download_and_prepare()
    return tfds.data_source(f"synthetic_heads/{config}", data_dir=str(data_dir))


def _records(data_dir, config):
    d = data_dir / "synthetic_heads" / config / str(shb.Builder.VERSION)
    files = sorted(d.glob("*.array_record*"))
    assert files
    return {f.name: f.read_bytes() for f in files}


def test_configs_share_ids_and_renderings(tiny, tmp_path):
    clean = _build(tmp_path, "clean")
    occ = _build(tmp_path, "occluded")
    spoon = _build(tmp_path, "spoon_level_2")
    for split, n in (("train", 16), ("test", 8)):
        assert len(clean[split]) == len(occ[split]) == len(spoon[split]) == n
        by_id = {}
        for name, ds in (("clean", clean), ("occluded", occ), ("spoon", spoon)):
            for i in range(n):
                e = ds[split][i]
                assert set(e) == set(FEATURE_KEYS)
                by_id.setdefault(e["id"], {})[name] = e
        assert len(by_id) == n and all(len(v) == 3 for v in by_id.values())
        for v in by_id.values():
            c, o, s = v["clean"], v["occluded"], v["spoon"]
            for k in ("yaw", "pitch", "roll", "face_box", "landmarks"):
                np.testing.assert_array_equal(c[k], o[k])
                np.testing.assert_array_equal(c[k], s[k])
            assert c["occluded_fraction"] == 0 and c["occluder"] == b""
            assert o["occluded_fraction"] > 0 and o["occluder"] != b""
            assert s["occluded_fraction"] > 0 and s["occluder"].startswith(b"spoon")
            ic, io = (cv2.imdecode(np.frombuffer(x["image"], np.uint8), cv2.IMREAD_COLOR) for x in (c, o))
            assert c["image"][:8] == b"\x89PNG\r\n\x1a\n" and ic.shape == (96, 96, 3)
            changed = (ic != io).any(-1)
            assert 0 < changed.mean() < 0.9  # the occluded twin is the clean image plus a local paste
            assert abs(c["yaw"]) < 99 and abs(c["pitch"]) < 99 and abs(c["roll"]) < 99
    train_ids = {clean["train"][i]["id"] for i in range(16)}
    assert not train_ids & {clean["test"][i]["id"] for i in range(8)}


def test_build_is_byte_identical(tiny, tmp_path):
    shb.base_rendering.cache_clear()
    _build(tmp_path / "a", "occluded")
    shb.base_rendering.cache_clear()  # b renders afresh: the memo must not change a byte
    _build(tmp_path / "b", "occluded")
    ra, rb = _records(tmp_path / "a", "occluded"), _records(tmp_path / "b", "occluded")
    assert ra.keys() == rb.keys() and all(ra[k] == rb[k] for k in ra)


def test_later_configs_reuse_the_base_renderings(tiny, tmp_path):
    shb.base_rendering.cache_clear()
    _build(tmp_path, "clean")
    assert shb.base_rendering.cache_info().misses == 16 + 8
    _build(tmp_path, "spoon_level_1")
    info = shb.base_rendering.cache_info()
    assert info.misses == 16 + 8 and info.hits == 16 + 8
