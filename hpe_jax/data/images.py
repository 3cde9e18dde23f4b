"""The one image codec: encoded bytes or a file -> RGB uint8, and RGB -> PNG / JPEG bytes.

Every reader of images goes through :func:`decode_image` (builders, the input pipeline) or
:func:`read_image` (files), so a bad image raises one :class:`~hpe_jax.data.errors.DataError` naming
the file or example. OpenCV decodes a truncated JPEG without failing (grey bottom rows, a libjpeg
warning on stderr), so the end marker is checked explicitly: JPEG end-of-image (``FFD9``, trailing
NUL/whitespace padding tolerated) and PNG ``IEND``.

A JPEG corrupt in the middle whose end marker is intact decodes too; libjpeg only warns on stderr
("Corrupt JPEG data: ..."), which OpenCV does not expose. :func:`decode_image_noting_corruption` catches
that warning from the stderr file descriptor (builders use it to count such files in their summary).

Decompression bombs: a few hundred bytes of JPEG can declare 30000 x 30000 pixels, and OpenCV allocates
them all before finding out the data is missing. :func:`declared_size` reads the width and height from
the header (JPEG frame header, PNG ``IHDR``, BMP, WebP, TIFF) without decoding, and
:func:`check_pixel_cap` refuses an image over :data:`DEFAULT_MAX_PIXELS` (50 MP; ``$HPE_MAX_IMAGE_PIXELS``
or the ``max_pixels`` argument changes it) with :class:`ImageTooLargeError`, so memory stays bounded by
the cap.
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
import threading

import cv2
import numpy as np

from hpe_jax.data.errors import DataError

JPEG_SOI, JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
PNG_SIGNATURE, PNG_IEND = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"
DEFAULT_MAX_PIXELS = 50_000_000  # 50 MP: 150 MB as RGB uint8; a 450 px AFLW image is 0.2 MP
MAX_PIXELS_ENV = "HPE_MAX_IMAGE_PIXELS"
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic): C0-CF less DHT C4, JPG C8, DAC CC.
JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


class ImageTooLargeError(DataError):
    """An image whose header declares more pixels than the cap (a decompression bomb, or just huge)."""


def max_pixels_from_env() -> int:
    """``$HPE_MAX_IMAGE_PIXELS`` (a positive integer) or :data:`DEFAULT_MAX_PIXELS`."""
    text = os.environ.get(MAX_PIXELS_ENV, "").strip()
    if not text:
        return DEFAULT_MAX_PIXELS
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise DataError(f"${MAX_PIXELS_ENV}: expected a positive integer (pixels), got {text!r}")
    return value


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the first start-of-frame segment, walking the marker segments from SOI."""
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:  # stray bytes between segments: libjpeg skips to the next marker, so do we
            i += 1
            continue
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # standalone markers, no length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            return None
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in JPEG_SOF:
            if i + 9 > n:
                return None
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return width, height
        i += 2 + length
    return None


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from tags 256 / 257 of the first image file directory."""
    order = "<" if data[:2] == b"II" else ">"
    try:
        (ifd,) = struct.unpack(order + "I", data[4:8])
        (count,) = struct.unpack(order + "H", data[ifd : ifd + 2])
        dims = {}
        for k in range(count):
            tag, kind, _, value = struct.unpack(order + "HHI4s", data[ifd + 2 + 12 * k : ifd + 14 + 12 * k])
            if tag in (256, 257):
                dims[tag] = struct.unpack(order + ("H" if kind == 3 else "I"), value[: 2 if kind == 3 else 4])[0]
    except struct.error:
        return None
    return (dims[256], dims[257]) if len(dims) == 2 else None


def _webp_size(data: bytes) -> tuple[int, int] | None:
    chunk, body = data[12:16], data[20:]
    if chunk == b"VP8X" and len(body) >= 10:
        return 1 + int.from_bytes(body[4:7], "little"), 1 + int.from_bytes(body[7:10], "little")
    if chunk == b"VP8 " and len(body) >= 10:
        w, h = struct.unpack("<HH", body[6:10])
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L" and len(body) >= 5:
        bits = int.from_bytes(body[1:5], "little")
        return 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF)
    return None


def declared_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) an encoded image declares in its header, without decoding it; None when the
    format is not one of JPEG, PNG, BMP, WebP, TIFF or its header cannot be read."""
    data = bytes(data[: 1 << 16]) if len(data) > 1 << 16 else bytes(data)  # headers live at the front
    if data.startswith(JPEG_SOI):
        return _jpeg_size(data)
    if data.startswith(PNG_SIGNATURE) and data[12:16] == b"IHDR":
        return struct.unpack(">II", data[16:24])
    if data.startswith(b"BM") and len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return abs(w), abs(h)  # a negative height is a top-down bitmap
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return _webp_size(data)
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return _tiff_size(data)
    return None


def check_pixel_cap(data: bytes, where: str, max_pixels: int | None = None) -> tuple[int, int]:
    """The declared (width, height) of ``data``; :class:`ImageTooLargeError` naming ``where``, the size and
    the cap when it declares more than ``max_pixels`` (None: :func:`max_pixels_from_env`), and
    :class:`DataError` when no size can be read from the header (nothing then bounds the decode)."""
    cap = max_pixels_from_env() if max_pixels is None else int(max_pixels)
    size = declared_size(data)
    if size is None:
        raise DataError(f"{where}: image bytes could not be decoded: no readable size in the header")
    w, h = size
    if w * h > cap:
        raise ImageTooLargeError(
            f"{where}: image declares {w} x {h} pixels ({w * h / 1e6:.1f} MP)"
            f", over the cap of {cap} pixels ({cap / 1e6:g} MP) "
            f"(raise the cap with ${MAX_PIXELS_ENV}, --max-pixels or max_pixels)"
        )
    return w, h


def check_complete(data: bytes, where: str) -> None:
    """Raise naming ``where`` unless ``data`` is a JPEG with its end marker or a PNG with its IEND chunk."""
    if data.startswith(JPEG_SOI):
        if not data.rstrip(b"\x00\r\n\t ").endswith(JPEG_EOI):
            raise DataError(f"{where}: truncated JPEG (no end-of-image marker)")
    elif data.startswith(PNG_SIGNATURE):
        if PNG_IEND not in data[-64:]:
            raise DataError(f"{where}: truncated PNG (no IEND chunk)")
    else:
        raise DataError(f"{where}: image bytes could not be decoded: not a JPEG or PNG file (starts with {data[:8]!r})")


def decode_image(data, where: str, max_pixels: int | None = None) -> np.ndarray:
    """JPEG/PNG bytes -> HxWx3 uint8 RGB; truncated or corrupt bytes raise :class:`DataError` naming ``where``,
    and an image declaring more than ``max_pixels`` (default :func:`max_pixels_from_env`) raises
    :class:`ImageTooLargeError` before anything is decoded.

    Also accepts what ``tfds.data_source`` returns for a bytes feature (a 0-d object array) and passes an
    already decoded HxWx3 uint8 array through unchanged.
    """
    if isinstance(data, np.ndarray):
        if data.dtype == np.uint8 and data.ndim == 3:
            return data
        data = data.item()
    data = bytes(data)
    check_complete(data, where)
    check_pixel_cap(data, where, max_pixels)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise DataError(f"{where}: image bytes could not be decoded (corrupt: OpenCV cannot decode them)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_image(path: str | os.PathLike, max_pixels: int | None = None) -> np.ndarray:
    """The JPEG/PNG file at ``path`` as HxWx3 uint8 RGB (errors name the file; ``max_pixels`` as in
    :func:`decode_image`)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise DataError(f"{path}: cannot read ({e})") from e
    return decode_image(data, str(path), max_pixels)


def encode_png(image_rgb: np.ndarray) -> bytes:
    """HxWx3 uint8 RGB -> PNG bytes (lossless)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise DataError("PNG encoding failed")
    return buf.tobytes()


def encode_jpeg(image_rgb: np.ndarray, quality: int) -> bytes:
    """HxWx3 uint8 RGB -> JPEG bytes at ``quality`` (0-100)."""
    ok, buf = cv2.imencode(
        ".jpg",
        cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR),
        [cv2.IMWRITE_JPEG_QUALITY, int(quality)],
    )
    if not ok:
        raise DataError("JPEG encoding failed")
    return buf.tobytes()


_STDERR_LOCK = threading.Lock()  # fd 2 is process-wide: one capture at a time
LIBJPEG_WARNINGS = ("Corrupt JPEG data", "Premature end of JPEG file", "Invalid JPEG file structure")


@contextlib.contextmanager
def _captured_stderr_fd():
    """What native code writes to file descriptor 2 inside the block (a one-element list, filled at exit)."""
    out: list[str] = []
    with _STDERR_LOCK, tempfile.TemporaryFile() as tmp:
        saved = os.dup(2)
        os.dup2(tmp.fileno(), 2)
        try:
            yield out
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            out.append(tmp.read().decode(errors="replace"))


def decode_image_noting_corruption(data, where: str, max_pixels: int | None = None) -> tuple[np.ndarray, str | None]:
    """:func:`decode_image`, plus libjpeg's corruption warning for a JPEG that decodes anyway (else None).

    Serialised (it redirects stderr for the duration of one decode): for builders, not the training loop.
    """
    data = data.item() if isinstance(data, np.ndarray) and data.dtype == object else data
    if not bytes(data[:2]) == JPEG_SOI:
        return decode_image(data, where, max_pixels), None
    with _captured_stderr_fd() as err:
        rgb = decode_image(data, where, max_pixels)
    text = err[0] if err else ""
    warning = next((line.strip() for line in text.splitlines() if line.startswith(LIBJPEG_WARNINGS)), None)
    if text and warning is None:
        os.write(2, text.encode())  # not ours: pass it on
    return rgb, warning
