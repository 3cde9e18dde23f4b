"""Input pipeline: Hopenet crops re-derived, flips, determinism, exact resume, padding, errors."""

import numpy as np
import pytest

from hpe_jax.data.crops import CropSpec, crop_resize, loosen_box, project_points, train_crop
from hpe_jax.data.datasets import DatasetRef, open_source
from hpe_jax.data.errors import DataError
from hpe_jax.data.images import decode_image
from hpe_jax.data.pipeline import ArraySource, ConcatSource, Loader, SubsetSource, normalize_images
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
    ld = Loader(ArraySource(ex), 4, CropSpec(image_size=32, blur_prob=0.0), train=True, seed=0, num_threads=1,
                clean_twin=ArraySource(twin))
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
    np.testing.assert_allclose(x[0, 0, 0], (1 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225]), rtol=1e-6)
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
