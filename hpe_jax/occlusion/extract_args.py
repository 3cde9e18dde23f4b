"""The command line of ``python -m hpe_jax.occlusion.extract`` (``hpe-extract-occluders``): argparse only, so
:mod:`hpe_jax.cli` and :mod:`hpe_jax.occlusion.extract` share it without an upward import."""

from __future__ import annotations

import argparse


def extract_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpe_jax.occlusion.extract",
        description="Cut occluders out of RGB-D recordings into an occluder library.",
    )
    p.add_argument("recordings", nargs="+", metavar="RECORDING_DIR", help="recording directories or .npz files")
    p.add_argument("--out", required=True, metavar="LIBRARY_DIR", help="occluder library directory to write")
    p.add_argument("--kind", help="occluder kind (default: each recording's directory name)")
    p.add_argument(
        "--face-box", metavar="x0,y0,x1,y1", help="face box in the first frame (default: face_boxes.json or detector)"
    )
    p.add_argument("--margin-mm", type=float, default=10.0, help="occluder must be this much nearer than the face (mm)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing library")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p
