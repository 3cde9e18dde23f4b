"""A tiny learnable in-memory dataset: the pose is drawn into the image as an oriented bar pattern."""

import numpy as np

from tests.helpers.examples import make_in_memory_examples


def toy_examples(n: int = 64, size: int = 48, seed: int = 0):
    rng = np.random.default_rng(seed)
    angles = rng.uniform(-60, 60, size=(n, 3)).astype(np.float32)
    yy, xx = np.mgrid[0:size, 0:size] / size
    images = []
    for yaw, pitch, roll in angles:
        r = 0.5 + 0.5 * np.sin(2 * np.pi * (xx * np.cos(np.radians(roll)) + yy * np.sin(np.radians(roll))) * 3)
        g = np.clip(0.5 + yaw / 120 + 0 * xx, 0, 1)
        b = np.clip(0.5 + pitch / 120 * (yy - 0.5) * 2, 0, 1)
        images.append((np.stack([r, g, b], -1) * 255).astype(np.uint8))
    boxes = [(8, 12, 40, 44)] * n
    return make_in_memory_examples(images, angles, boxes=boxes)
