"""The default occluder library: cut-outs of synthetic RGB-D recordings of every occluder kind.

Built deterministically (fixed seed) the paper's way: for each kind, ``RECORDINGS_PER_KIND`` Kinect-noise
recordings of ``FRAMES_PER_RECORDING`` frames are written by :func:`write_synthetic_recording` and cut
with the RGB-D extractor :func:`hpe_jax.occlusion.extract.extract_recording` (DBSCAN face depth,
threshold in front of the face). Cached under ``default_data_dir()/occluders/synthetic_v1`` (or
``cache_dir``) and rebuilt only when missing; a cache that exists but is corrupt raises
:class:`LibraryError` naming it (delete it to rebuild).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from hpe_jax.core.paths import default_data_dir
from hpe_jax.occlusion.extract import extract_recording
from hpe_jax.occlusion.library import LibraryError, OccluderLibrary, load_library, write_library
from hpe_jax.synthetic.occluders import OCCLUDER_KINDS
from hpe_jax.synthetic.recordings import write_synthetic_recording

LIBRARY_NAME = "synthetic_v1"
LIBRARY_SEED = 20240501
RECORDINGS_PER_KIND = 3
FRAMES_PER_RECORDING = 5  # 1 clean + 4 occluded
RECORDING_SIZE = (320, 240)


def default_library_dir(cache_dir=None) -> Path:
    return Path(cache_dir) if cache_dir is not None else default_data_dir() / "occluders" / LIBRARY_NAME


def build_occluders(work_dir: Path) -> list:
    """Write the recordings under ``work_dir`` and cut them with the extractor; all kinds, fixed seed."""
    occluders = []
    for kind in OCCLUDER_KINDS:
        found = 0
        for r in range(RECORDINGS_PER_KIND):
            rec = write_synthetic_recording(
                work_dir / f"{kind}_{r:02d}",
                occluder_kind=kind,
                num_frames=FRAMES_PER_RECORDING,
                seed=LIBRARY_SEED + r,
                size=RECORDING_SIZE,
                noise="kinect",
            )
            result = extract_recording(rec, kind=kind, keep_masks=False)
            for occ in result.occluders:
                occ.meta.pop("source_recording", None)  # a temp path: would make the manifest non-reproducible
            occluders += result.occluders
            found += len(result.occluders)
        if found == 0:
            raise LibraryError(
                f"the extractor cut no {kind!r} occluder from {RECORDINGS_PER_KIND} synthetic recordings"
            )
    return occluders


def default_library(cache_dir=None) -> OccluderLibrary:
    """The cached default library (built on first use, deterministic)."""
    path = default_library_dir(cache_dir)
    if not (path / "manifest.json").is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=".recordings-", dir=path.parent) as work:
            occluders = build_occluders(Path(work))
        source = {
            "generator": "hpe_jax.occlusion.default_library",
            "name": LIBRARY_NAME,
            "seed": LIBRARY_SEED,
            "kinds": list(OCCLUDER_KINDS),
            "recordings_per_kind": RECORDINGS_PER_KIND,
            "frames_per_recording": FRAMES_PER_RECORDING,
            "recording_size": list(RECORDING_SIZE),
            "noise": "kinect",
            "cutter": "hpe_jax.occlusion.extract.extract_recording",
        }
        try:
            write_library(path, occluders, source)
        except LibraryError:
            if not (path / "manifest.json").is_file():  # not a concurrent builder winning the rename
                raise
    return load_library(path)
