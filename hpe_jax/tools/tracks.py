"""Faces followed from frame to frame in a video: a box continues a track only when it overlaps the
track's last box and its size changed little (:class:`TrackGate`), a hard cut ends every track, and
``--smooth N`` averages a track's last N frames, never across a break (:class:`PoseSmoother`)."""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np

from hpe_jax.occlusion.face_detect import box_area, box_iou


@dataclasses.dataclass(frozen=True)
class TrackGate:
    """When a face box may continue a track (else it starts a new one).

    ``min_iou``: overlap with the track's last box. ``max_size_change``: ratio of the two boxes' sides
    (square roots of the areas), either way. ``max_frame_change``: a hard cut ends every track: the mean
    absolute difference (0..255) of the 32 x 32 grey thumbnails of consecutive frames above it. Measured on
    the AFLW2000 sample (450 px): a frame moved by 3 or 10 px changes by at most 20.4; a cut to another
    sample image by at least 26.0 (median 82). The box gates alone would not do: between consecutive sample
    images (different people, centred faces) MTCNN's boxes overlap by IoU 0.63 (median) and 69% pass
    both box gates.
    """

    min_iou: float = 0.3
    max_size_change: float = 1.25
    max_frame_change: float = 24.0

    def continues(self, box, last_box) -> bool:
        if box_iou(box, last_box) < self.min_iou:
            return False
        a, b = box_area(box), box_area(last_box)
        return a > 0 and b > 0 and max(a / b, b / a) <= self.max_size_change**2


def frame_thumbnail(rgb: np.ndarray) -> np.ndarray:
    """32 x 32 grey float32 thumbnail of a frame (what :attr:`TrackGate.max_frame_change` compares)."""
    img = np.asarray(rgb)
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    return cv2.resize(grey, (32, 32), interpolation=cv2.INTER_AREA).astype(np.float32)


class PoseSmoother:
    """Per-face tracks and a moving average over each track's last ``window`` frames.

    Each frame's boxes are matched greedily (highest IoU first) to the tracks seen within the last
    ``window`` frames, among the pairs :class:`TrackGate` lets through; unmatched boxes start new tracks,
    and a hard cut (``frame`` given and changed beyond the gate) ends every track first. A track's average
    covers its own frames only, so nothing is smoothed across a break. ``window <= 1`` returns the raw
    angles (tracks are still assigned). ``cuts`` lists the frames where a cut was seen.
    """

    def __init__(self, window: int, gate: TrackGate = TrackGate()):
        self.window = max(1, int(window))
        self.gate = gate
        self.tracks: dict[int, dict] = {}
        self.cuts: list[int] = []
        self._next_id = 0
        self._last_thumbnail = None

    def _hard_cut(self, index: int, image) -> bool:
        if image is None:
            return False
        thumb = frame_thumbnail(image)
        last, self._last_thumbnail = self._last_thumbnail, thumb
        return last is not None and float(np.abs(thumb - last).mean()) > self.gate.max_frame_change

    def update(self, frame: int, boxes: Sequence, poses: np.ndarray, image=None) -> tuple[list[int], np.ndarray]:
        """Track ids and smoothed angles of this frame's faces (``image``: the frame, for cut detection)."""
        if self._hard_cut(frame, image):
            self.tracks = {}
            self.cuts.append(frame)
        live = {t: v for t, v in self.tracks.items() if frame - v["last"] <= self.window}
        self.tracks = live
        pairs = sorted(
            (
                (box_iou(b, v["box"]), i, t)
                for i, b in enumerate(boxes)
                for t, v in live.items()
                if self.gate.continues(b, v["box"])
            ),
            reverse=True,
        )
        assigned: dict[int, int] = {}
        used: set[int] = set()
        for _, i, t in pairs:
            if i not in assigned and t not in used:
                assigned[i] = t
                used.add(t)
        ids, out = [], np.zeros((len(boxes), 3), np.float64)
        for i, b in enumerate(boxes):
            t = assigned.get(i)
            if t is None:
                t, self._next_id = self._next_id, self._next_id + 1
                self.tracks[t] = {"history": collections.deque(maxlen=self.window)}
            track = self.tracks[t]
            track.update(box=list(b), last=frame)
            track["history"].append(np.asarray(poses[i], np.float64))
            ids.append(t)
            out[i] = np.mean(track["history"], axis=0)
        return ids, out
