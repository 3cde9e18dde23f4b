"""Input pipeline: Hopenet crops re-derived, flips, determinism, exact resume, padding, errors."""

import numpy as np
import pytest

from hpe_jax.builds.datasets import open_source
from hpe_jax.data.crop_spec import CropSpec
from hpe_jax.data.crops import crop_resize, loosen_box, project_points, train_crop
from hpe_jax.data.errors import DataError
from hpe_jax.data.images import decode_image
from hpe_jax.data.pipeline import ArraySource, ConcatSource, Loader, SubsetSource, normalize_images
from hpe_jax.data.refs import DatasetRef
from tests.helpers.examples import make_in_memory_examples


def hopenet_train_box(x_min, y_min, x_max, y_max, k):
    # Transcribed from Hopenet's datasets.py (Pose_300W_LP.__getitem__), sequential updates included.
    x_min -= 0.6 * k * abs(x_max - x_min)
    y_min -= 2 * k * abs(y_max - y_min)
    x_max += 0.6 * k * abs(x_max - x_min)
    y_max += 0.6 * k * abs(y_max - y_min)
    return x_min, y_min, x_max, y_max


def hopenet_aflw_box(x_min, y_min, x_max, y_max, k=0.20):
    # Hopenet's AFLW2000 test crop.
    x_min -= 2 * k * abs(x_max - x_min)
    y_min -= 2 * k * abs(y_max - y_min)
    x_max += 2 * k * abs(x_max - x_min)
    y_max += 0.6 * k * abs(y_max - y_min)
    return x_min, y_min, x_max, y_max


@pytest.mark.parametrize("k", [0.2, 0.31, 0.3999])
def test_loosen_box_is_hopenets(k):
    box = (100.0, 120.0, 180.0, 210.0)
    np.testing.assert_allclose(loosen_box(box, k), hopenet_train_box(*box, k))
    np.testing.assert_allclose(loosen_box(box, 0.2, CropSpec().eval_margins), hopenet_aflw_box(*box))


def test_crop_resize_maps_box_to_output_and_flip_mirrors():
    img = np.zeros((100, 120, 3), np.uint8)
    img[40:50, 30:40] = 255  # a bright square
    box = (20, 30, 80, 90)
    out = crop_resize(img, box, 60)
    ys, xs = np.nonzero(out[..., 0] > 128)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (10, 19, 10, 19)
    flipped = crop_resize(img, box, 60, flip=True)
    np.testing.assert_array_equal(flipped, out[:, ::-1])
    np.testing.assert_allclose(project_points([[30, 40]], box, 60), [[10, 10]])
    # outside the image: black, like PIL's crop
    assert crop_resize(img, (-50, -50, 0, 0), 8).max() == 0


def test_train_crop_flip_negates_yaw_and_roll():
    img = np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)
    spec = CropSpec(image_size=32, flip_prob=1.0, blur_prob=0.0)
    _, a = train_crop(img, (16, 16, 48, 48), [30.0, -10.0, 5.0], np.random.default_rng(1), spec)
    np.testing.assert_allclose(a, [-30.0, -10.0, -5.0])


def examples(n=10):
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (40, 40, 3), np.uint8) for _ in range(n)]
    return make_in_memory_examples(imgs, rng.uniform(-80, 80, (n, 3)))


def test_training_stream_is_deterministic_and_resumes_exactly():
    src = ArraySource(examples(20))
    ld = Loader(src, 4, CropSpec(image_size=32), train=True, seed=3, num_threads=2)
    full = list(ld.epoch(1))
    again = list(Loader(src, 4, CropSpec(image_size=32), train=True, seed=3, num_threads=1).epoch(1))
    tail = list(ld.epoch(1, start_step=2))
    assert len(full) == ld.steps_per_epoch == 5
    for a, b in zip(full, again):
        np.testing.assert_array_equal(a["image"], b["image"])
    for a, b in zip(full[2:], tail):
        np.testing.assert_array_equal(a["image"], b["image"])
        np.testing.assert_array_equal(a["index"], b["index"])
    other_epoch = next(ld.epoch(2))
    assert not np.array_equal(other_epoch["index"], full[0]["index"])
    assert sorted(np.concatenate([b["index"] for b in full]).tolist()) == list(range(20))


def test_eval_pads_the_last_batch():
    src = ArraySource(examples(10))
    batches = list(Loader(src, 4, CropSpec(image_size=32), train=False).epoch(0))
    assert [b["valid"].sum() for b in batches] == [4, 4, 2]
    assert all(b["image"].shape == (4, 32, 32, 3) for b in batches)
    assert batches[-1]["index"].tolist() == [8, 9, -1, -1]


def test_clean_twin_gets_the_same_crop():
    ex = examples(8)
    twin = [dict(e) for e in ex][::-1]  # same ids, other order
    ld = Loader(
        ArraySource(ex),
        4,
        CropSpec(image_size=32, blur_prob=0.0),
        train=True,
        seed=0,
        num_threads=1,
        clean_twin=ArraySource(twin),
    )
    b = next(ld.epoch(0))
    np.testing.assert_array_equal(b["image"], b["clean_image"])  # identical pixels -> identical crops


def test_errors_name_the_example_and_the_spec():
    bad = dict(examples(1)[0], image=b"\x89PNG not really")
    with pytest.raises(DataError, match="ex000000.*could not be decoded"):
        next(Loader(ArraySource([bad] * 4), 2, CropSpec(image_size=32), train=True).epoch(0))
    with pytest.raises(DataError, match="builder/config:split"):
        DatasetRef.parse("synthetic_heads")
    with pytest.raises(DataError, match="fewer than one batch"):
        Loader(ArraySource(examples(3)), 4, CropSpec(), train=True)
    with pytest.raises(DataError, match="unknown dataset builder"):
        open_source("no_such_builder/clean:test")


def test_missing_real_dataset_names_the_manual_download(tmp_path, monkeypatch):
    monkeypatch.setenv("HPE_MANUAL_DIR", str(tmp_path / "manual"))
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(DataError, match="downloaded by hand.*aflw2000_3d"):
        open_source("aflw2000_3d/clean:test", tmp_path / "tfds")


def test_concat_subset_and_normalisation():
    a, b = ArraySource(examples(3)), ArraySource(examples(2))
    c = ConcatSource([a, b])
    assert len(c) == 5 and c[3] is b[0] and len(SubsetSource(c, 4)) == 4
    x = np.asarray(normalize_images(np.full((1, 2, 2, 3), 255, np.uint8)))
    np.testing.assert_allclose(
        x[0, 0, 0], (1 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225]), rtol=1e-6
    )
    assert decode_image(a[0]["image"], "x").shape == (40, 40, 3)


def test_real_builder_is_built_from_the_manual_dir_on_first_use(tmp_path, monkeypatch):
    import shutil
    from pathlib import Path

    dummy = Path(__file__).resolve().parent.parent / "data_builders" / "aflw2000_3d" / "dummy_data" / "AFLW2000"
    shutil.copytree(dummy, tmp_path / "manual" / "aflw2000_3d" / "AFLW2000")
    monkeypatch.setenv("HPE_MANUAL_DIR", str(tmp_path / "manual"))
    src = open_source("aflw2000_3d/clean:test", tmp_path / "tfds")
    assert len(src) == 4 and src.builder_info["name"] == "aflw2000_3d"
    batches = list(Loader(src, 4, CropSpec(image_size=32), train=False).epoch(0))
    assert batches[0]["image"].shape == (4, 32, 32, 3)


# --------------------------------------------------------------------------------------------- grain, hosts


def batches_of(loader, epoch=0, start_step=0):
    return list(loader.epoch(epoch, start_step))


def assert_same_batches(xs, ys):
    assert len(xs) == len(ys)
    for a, b in zip(xs, ys):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("processes", [0, 2])
@pytest.mark.slow
def test_grain_backend_gives_the_threads_batches(processes):
    src = ArraySource(examples(22))
    spec = CropSpec(image_size=32)
    threads = Loader(src, 4, spec, train=True, seed=5, num_threads=2)
    grain_ld = Loader(src, 4, spec, train=True, seed=5, num_threads=2, backend="grain", num_processes=processes)
    assert_same_batches(batches_of(threads, 3), batches_of(grain_ld, 3))
    assert_same_batches(batches_of(threads, 3, 2), batches_of(grain_ld, 3, 2))  # exact resume
    evals = [batches_of(Loader(src, 4, spec, train=False, backend=b)) for b in ("threads", "grain")]
    assert_same_batches(*evals)
    assert [b["valid"].sum() for b in evals[1]] == [4, 4, 4, 4, 4, 2]
    assert evals[1][-1]["image"].dtype == np.uint8


def test_grain_backend_raises_the_examples_error():
    bad = dict(examples(1)[0], image=b"\x89PNG not really")
    with pytest.raises(DataError, match="ex000000.*could not be decoded"):
        next(Loader(ArraySource([bad] * 4), 2, CropSpec(image_size=32), train=True, backend="grain").epoch(0))
    with pytest.raises(ValueError, match="backend"):
        Loader(ArraySource(examples(4)), 2, CropSpec(), train=True, backend="tf.data")


@pytest.mark.parametrize("backend", ["threads", "grain"])
@pytest.mark.parametrize("train", [True, False])
def test_each_host_reads_its_rows_of_the_global_batch(backend, train):
    # Two simulated jax processes: each decodes only its half, and the halves make the one-process batch.
    src = ArraySource(examples(11))
    spec = CropSpec(image_size=32)
    kw = dict(train=train, seed=1, num_threads=1, backend=backend)
    whole = batches_of(Loader(src, 4, spec, shard=(0, 1), **kw), 1)
    hosts = [batches_of(Loader(src, 4, spec, shard=(p, 2), **kw), 1) for p in range(2)]
    assert len(hosts[0]) == len(hosts[1]) == len(whole)  # every host runs every step
    for w, h0, h1 in zip(whole, hosts[0], hosts[1]):
        assert h0["image"].shape[0] == h1["image"].shape[0] == 2
        for k in w:
            np.testing.assert_array_equal(np.concatenate([h0[k], h1[k]]), w[k], err_msg=k)
    if not train:  # 11 = 4 + 4 + 3: the second host's last rows are [10, pad]
        assert hosts[1][-1]["index"].tolist() == [10, -1] and hosts[1][-1]["valid"].tolist() == [True, False]
    with pytest.raises(ValueError, match="not divisible by the 3 processes"):
        next(Loader(src, 4, spec, shard=(0, 3), **kw).epoch(0))


def test_host_shard_is_the_jax_process_and_workers_the_affinity(monkeypatch):
    import jax

    from hpe_jax.data import pipeline

    monkeypatch.setattr(jax, "process_index", lambda: 1)
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    ld = Loader(ArraySource(examples(8)), 4, CropSpec(image_size=32), train=False, shard=pipeline.host_shard())
    assert ld.plan(0).tolist() == [[2, 3], [6, 7]]
    assert Loader(ArraySource(examples(8)), 4, CropSpec(image_size=32), train=False).plan(0).shape == (2, 4)
    monkeypatch.setattr(pipeline.os, "sched_getaffinity", lambda pid: {0, 3, 5}, raising=False)
    assert pipeline.default_workers() == 3


def test_a_tfrecord_build_is_named(tmp_path, monkeypatch):
    import json

    import data_builders.synthetic_heads.synthetic_heads_dataset_builder as shb

    # TFDS cannot write tfrecord without TensorFlow: build as array_record, then mark the build as
    # tfrecord (tfds build's default) in its dataset_info.json, the file TFDS reads the format from.
    monkeypatch.setattr(shb.Builder, "SPLIT_SIZES", {"train": 4, "test": 4})
    open_source("synthetic_heads/clean:test", tmp_path)
    (info_path,) = tmp_path.glob("synthetic_heads/clean/*/dataset_info.json")
    info = json.loads(info_path.read_text())
    assert info["fileFormat"] == "array_record"
    info_path.write_text(json.dumps(dict(info, fileFormat="tfrecord")))
    with pytest.raises(DataError, match="built as tfrecord; rebuild with --file_format array_record"):
        open_source("synthetic_heads/clean:test", tmp_path)
