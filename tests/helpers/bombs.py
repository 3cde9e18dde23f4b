"""Decompression bombs (tests only): tiny image files whose header declares a huge size."""

from __future__ import annotations

import struct

import numpy as np

from hpe_jax.data.images import encode_jpeg

SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start of frame (not DHT, JPG, DAC)


def jpeg_declaring(width: int, height: int) -> bytes:
    """An 8 x 8 baseline JPEG (a few hundred bytes, end marker intact) whose frame header says
    ``width`` x ``height``: libjpeg allocates the declared size before it finds the data missing."""
    data = bytearray(encode_jpeg(np.full((8, 8, 3), 128, np.uint8), 90))
    i = 2
    while data[i + 1] not in SOF_MARKERS:
        i += 2 + struct.unpack(">H", data[i + 2 : i + 4])[0]
    data[i + 5 : i + 9] = struct.pack(">HH", height, width)
    return bytes(data)
