"""How much of the face the pasted occluders cover, per placement, on AFLW2000-3D-format images.

    python -m hpe_jax.occlusion.coverage DIR [--library LIBRARY_DIR] [--seeds 10]

For every ``imageNNNNN.jpg`` + ``.mat`` in ``DIR``: the face box is the builder's (bounding box of the
present ``pt2d`` landmarks), the face region is the convex hull of the 68 ``pt3d_68`` points (jaw line
and brows, so the forehead above the brows is not counted). Each image is occluded ``--seeds`` times
per placement (``random``, ``recorded``) with the occluder library (default: the synthetic one), and
the covered fraction of the face region is reported as mean and median %.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from hpe_jax.data import mat_labels
from hpe_jax.occlusion.default_library import default_library
from hpe_jax.occlusion.library import load_library
from hpe_jax.occlusion.superimpose import PLACEMENTS, occlude_example


def face_hull(shape, points) -> np.ndarray:
    """Boolean HxW convex hull of ``points`` (n x 2, x y)."""
    mask = np.zeros(shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(points).astype(np.int32)), 1)
    return mask.astype(bool)


def load_faces(directory) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """``[(stem, rgb image, face box, face region)]`` of the images in ``directory``."""
    out = []
    for jpg in sorted(Path(directory).glob("*.jpg")):
        mat = mat_labels.load_mat(jpg.with_suffix(".mat"))
        lm = mat_labels.landmarks_from_mat(mat, jpg.with_suffix(".mat"))
        box = mat_labels.landmark_box(lm)
        bgr = cv2.imread(str(jpg), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{jpg}: unreadable image")
        region = face_hull(bgr.shape, mat_labels.landmarks_from_mat(mat, jpg, key="pt3d_68"))
        out.append((jpg.stem, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), box, region))
    if not out:
        raise ValueError(f"{directory}: no .jpg + .mat pairs")
    return out


def coverage(faces, library, seeds: int = 10) -> dict[str, np.ndarray]:
    """``{placement: covered fractions}`` over every face and seed."""
    return {
        p: np.array(
            [
                occlude_example(img, box, library, stem, seed, face_mask=region, placement=p).occluded_fraction
                for stem, img, box, region in faces
                for seed in range(seeds)
            ]
        )
        for p in PLACEMENTS
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hpe_jax.occlusion.coverage", description=__doc__.splitlines()[0])
    p.add_argument("directory")
    p.add_argument("--library", default=None, help="occluder library dir (default: the synthetic library)")
    p.add_argument("--seeds", type=int, default=10)
    args = p.parse_args(argv)
    try:
        faces = load_faces(args.directory)
        library = load_library(args.library) if args.library else default_library()
        fracs = coverage(faces, library, args.seeds)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{len(faces)} faces x {args.seeds} seeds, library {library.path} ({len(library)} occluders)")
    for placement, f in fracs.items():
        print(
            f"{placement:>9}: covered face {100 * f.mean():.1f} % mean, {100 * np.median(f):.1f} % median "
            f"(10th-90th percentile {100 * np.percentile(f, 10):.1f}-{100 * np.percentile(f, 90):.1f} %)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
