"""The one image codec: encoded bytes or a file -> RGB uint8, and RGB -> PNG / JPEG bytes.

Every reader of images goes through :func:`decode_image` (builders, the input pipeline) or
:func:`read_image` (files), so a bad image raises one :class:`~hpe_jax.data.errors.DataError` naming
the file or example. OpenCV decodes a truncated JPEG without failing (grey bottom rows, a libjpeg
warning on stderr), so the end marker is checked explicitly: JPEG end-of-image (``FFD9``, trailing
NUL/whitespace padding tolerated) and PNG ``IEND``.

A JPEG corrupt in the middle whose end marker is intact decodes too; libjpeg only warns on stderr
("Corrupt JPEG data: ..."), which OpenCV does not expose. :func:`decode_image_noting_corruption` catches
that warning from the stderr file descriptor (builders use it to count such files in their summary).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading

import cv2
import numpy as np

from hpe_jax.data.errors import DataError

JPEG_SOI, JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
PNG_SIGNATURE, PNG_IEND = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"


def check_complete(data: bytes, where: str) -> None:
    """Raise naming ``where`` unless ``data`` is a JPEG with its end marker or a PNG with its IEND chunk."""
    if data.startswith(JPEG_SOI):
        if not data.rstrip(b"\x00\r\n\t ").endswith(JPEG_EOI):
            raise DataError(f"{where}: truncated JPEG (no end-of-image marker)")
    elif data.startswith(PNG_SIGNATURE):
        if PNG_IEND not in data[-64:]:
            raise DataError(f"{where}: truncated PNG (no IEND chunk)")
    else:
        raise DataError(f"{where}: image bytes could not be decoded: not a JPEG or PNG file "
                        f"(starts with {data[:8]!r})")


def decode_image(data, where: str) -> np.ndarray:
    """JPEG/PNG bytes -> HxWx3 uint8 RGB; truncated or corrupt bytes raise :class:`DataError` naming ``where``.

    Also accepts what ``tfds.data_source`` returns for a bytes feature (a 0-d object array) and passes an
    already decoded HxWx3 uint8 array through unchanged.
    """
    if isinstance(data, np.ndarray):
        if data.dtype == np.uint8 and data.ndim == 3:
            return data
        data = data.item()
    data = bytes(data)
    check_complete(data, where)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise DataError(f"{where}: image bytes could not be decoded (corrupt: OpenCV cannot decode them)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """The JPEG/PNG file at ``path`` as HxWx3 uint8 RGB (errors name the file)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise DataError(f"{path}: cannot read ({e})") from e
    return decode_image(data, str(path))


def encode_png(image_rgb: np.ndarray) -> bytes:
    """HxWx3 uint8 RGB -> PNG bytes (lossless)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise DataError("PNG encoding failed")
    return buf.tobytes()


def encode_jpeg(image_rgb: np.ndarray, quality: int) -> bytes:
    """HxWx3 uint8 RGB -> JPEG bytes at ``quality`` (0-100)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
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


def decode_image_noting_corruption(data, where: str) -> tuple[np.ndarray, str | None]:
    """:func:`decode_image`, plus libjpeg's corruption warning for a JPEG that decodes anyway (else None).

    Serialised (it redirects stderr for the duration of one decode): for builders, not the training loop.
    """
    data = data.item() if isinstance(data, np.ndarray) and data.dtype == object else data
    if not bytes(data[:2]) == JPEG_SOI:
        return decode_image(data, where), None
    with _captured_stderr_fd() as err:
        rgb = decode_image(data, where)
    text = err[0] if err else ""
    warning = next((line.strip() for line in text.splitlines() if line.startswith(LIBJPEG_WARNINGS)), None)
    if text and warning is None:
        os.write(2, text.encode())  # not ours: pass it on
    return rgb, warning
