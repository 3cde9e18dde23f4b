"""The one image codec: round trips, truncation caught everywhere, errors naming the file or example."""

import numpy as np
import pytest

from hpe_jax.data.crops import CropSpec
from hpe_jax.data.errors import DataError
from hpe_jax.data import images
from hpe_jax.data.images import decode_image, encode_jpeg, encode_png, read_image
from hpe_jax.data.pipeline import ArraySource, Loader
from tests.helpers.examples import make_in_memory_examples


def _image(seed=0):
    return np.random.default_rng(seed).integers(0, 256, (24, 32, 3), np.uint8)


def test_png_round_trip_is_exact_and_jpeg_close():
    img = _image()
    np.testing.assert_array_equal(decode_image(encode_png(img), "x"), img)
    jpg = decode_image(encode_jpeg(np.full((24, 32, 3), (200, 40, 90), np.uint8), 95), "x")
    assert jpg.shape == (24, 32, 3) and np.abs(jpg.astype(int) - (200, 40, 90)).max() <= 4  # RGB order kept


def test_truncated_files_raise_naming_where():
    jpg, png = encode_jpeg(_image(), 95), encode_png(_image())
    assert decode_image(jpg + b"\x00\x00\n", "x").shape == (24, 32, 3)  # trailing padding is tolerated
    with pytest.raises(DataError, match="a.jpg: truncated JPEG"):
        decode_image(jpg[:-50], "a.jpg")
    with pytest.raises(DataError, match="b.png: truncated PNG"):
        decode_image(png[:-20], "b.png")
    with pytest.raises(DataError, match="c: image bytes could not be decoded"):
        decode_image(b"GIF89a....", "c")


def test_read_image_names_the_file(tmp_path):
    (tmp_path / "ok.png").write_bytes(encode_png(_image()))
    np.testing.assert_array_equal(read_image(tmp_path / "ok.png"), _image())
    (tmp_path / "cut.jpg").write_bytes(encode_jpeg(_image(), 90)[:-30])
    with pytest.raises(DataError, match=r"cut\.jpg: truncated JPEG"):
        read_image(tmp_path / "cut.jpg")
    with pytest.raises(DataError, match=r"missing\.png: cannot read"):
        read_image(tmp_path / "missing.png")


def test_loader_rejects_a_truncated_jpeg_naming_the_example():
    ex = make_in_memory_examples([_image(i) for i in range(4)], np.zeros((4, 3)))
    ex[2] = dict(ex[2], image=encode_jpeg(_image(2), 95)[:-40])
    with pytest.raises(DataError, match="ex000002.*truncated JPEG"):
        list(Loader(ArraySource(ex), 2, CropSpec(image_size=32), train=False, num_threads=1).epoch(0))


def test_a_jpeg_corrupt_in_the_middle_decodes_with_the_libjpeg_warning_noted():
    rgb = (np.arange(64 * 64 * 3) % 251).astype(np.uint8).reshape(64, 64, 3)
    good = images.encode_jpeg(rgb, 90)
    m = len(good) // 2
    bad = good[:m] + bytes(200) + good[m + 200:]
    _, warning = images.decode_image_noting_corruption(good, "good.jpg")
    assert warning is None
    img, warning = images.decode_image_noting_corruption(bad, "bad.jpg")
    assert img.shape == (64, 64, 3) and warning is not None and warning.startswith("Corrupt JPEG data")
    png = images.encode_png(rgb)
    assert images.decode_image_noting_corruption(png, "x.png")[1] is None
