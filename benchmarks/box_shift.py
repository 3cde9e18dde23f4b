"""How far a model's angles move when the face box (and the landmarks it may crop from) shifts a few pixels.

A detector's box is never the landmark box: on identical repeated video frames a 2-6 px shift of the box
moved one model's yaw from 1.6 to 11.9 deg (issue 43). For each model and each shift ``s`` (px), every
in-range face is predicted with its box and landmarks translated by ``s`` to the left, right, up and down;
the row gives the mean absolute change of each angle against the unshifted prediction (degrees), the 95th
percentile of the largest change per face, and ``s`` as a share of the median face-box side.

    python -m benchmarks.box_shift --dataset-dir ../shared/data/aflw2000_sample --peers fsanet,whenet,lightweight
    python -m benchmarks.box_shift --dataset synthetic_heads/occluded_smoke --checkpoint smoke=EXPORT

Models: ``--peers`` (shipped names or spec files) and ``--checkpoint [NAME=]EXPORT`` (repeatable), each
cropping as it does everywhere else (:class:`hpe_jax.evaluation.inference.Predictor`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from benchmarks.common import parse_int_list, parse_str_list, report
from hpe_jax.cli import add_occluder_argument

DIRECTIONS = ((-1, 0), (1, 0), (0, -1), (0, 1))  # left, right, up, down
COLUMNS = ("model", "set", "shift_px", "shift_pct", "faces", "yaw", "pitch", "roll", "mean", "p95_max", "mae_mean")


def in_range(records, max_examples: int | None) -> list[dict]:
    """The records with every angle within the evaluation range (the faces every table scores)."""
    from hpe_jax.evaluation.metrics import in_range_mask

    kept = [r for r in records if in_range_mask(np.asarray(r["angles"])[None])[0]]
    return kept[:max_examples] if max_examples else kept


def shifted(records: list[dict], dx: float, dy: float, spec=None) -> tuple[list, list]:
    """Boxes ``[x0, y0, x1, y1]`` and landmarks ``[K, 2]`` of ``records`` moved by (dx, dy); ``spec``: a
    peer's, whose crop may read other landmarks (:func:`hpe_jax.harness.peers.crop_landmarks`)."""
    from hpe_jax.harness.peers import crop_landmarks

    boxes = [np.asarray(r["face_box"], np.float64) + np.array([dx, dy, dx, dy]) for r in records]
    marks = [crop_landmarks(spec, r) if spec is not None else r["landmarks"] for r in records]
    return boxes, [shifted_landmarks(m, dx, dy) for m in marks]


def shifted_landmarks(landmarks, dx: float, dy: float) -> np.ndarray:
    """The present landmarks moved; AFLW2000's markers of missing ones ((-1, 452), any negative
    coordinate) stay as they are: moved, (-1, 452) became (1, 452), a "present" point that stretched the
    box to the image's bottom."""
    lm = np.asarray(landmarks, np.float64).reshape(-1, 2).copy()
    present = (lm[:, 0] >= 0) & (lm[:, 1] >= 0)
    lm[present] += np.array([dx, dy])
    return lm


def predict_all(predictor, records: list[dict], dx: float, dy: float, batch: int) -> np.ndarray:
    out = []
    for i in range(0, len(records), batch):
        chunk = records[i : i + batch]
        boxes, marks = shifted(chunk, dx, dy, getattr(predictor, "spec", None))
        out.append(np.asarray(predictor.predict([r["image"] for r in chunk], boxes, marks), np.float64))
    return np.concatenate(out)


def angle_change(a, b) -> np.ndarray:
    """|a - b| in degrees on the circle (a full-range yaw of 179 then -179 moved by 2, not 358)."""
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


def shift_rows(name: str, set_name: str, predictor, records: list[dict], shifts, batch: int) -> list[dict]:
    """One row per shift: the change of each angle against the unshifted prediction."""
    labels = np.stack([np.asarray(r["angles"], np.float64) for r in records])
    base = predict_all(predictor, records, 0, 0, batch)
    side = float(np.median([max(b[2] - b[0], b[3] - b[1]) for b in (np.asarray(r["face_box"]) for r in records)]))
    mae = float(np.abs(base - labels).mean())
    rows = []
    for s in shifts:
        deltas = np.stack(
            [np.abs(predict_all(predictor, records, s * dx, s * dy, batch) - base) for dx, dy in DIRECTIONS]
        )
        per_angle = deltas.mean(axis=(0, 1))  # [3]: over directions and faces
        rows.append(
            {
                "model": name,
                "set": set_name,
                "shift_px": s,
                "shift_pct": round(100 * s / side, 1),
                "faces": len(records),
                **{a: round(float(v), 3) for a, v in zip(("yaw", "pitch", "roll"), per_angle)},
                "mean": round(float(per_angle.mean()), 3),
                "p95_max": round(float(np.percentile(deltas.max(axis=(0, 2)), 95)), 3),
                "mae_mean": round(mae, 3),
            }
        )
    return rows


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.box_shift", description=__doc__.split("\n\n")[0])
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--dataset-dir", help="a folder of AFLW2000-style imageNNNNN.jpg + .mat pairs")
    where.add_argument("--dataset", help="a TFDS set, builder/config (its test split), built on first use")
    p.add_argument("--data-dir", default=None, help="TFDS data dir for --dataset")
    add_occluder_argument(p)
    p.add_argument("--peers", type=parse_str_list, default=[], help="shipped peer names or spec files, a,b,c")
    p.add_argument("--checkpoint", action="append", default=[], help="[NAME=]EXPORT of one of our models")
    p.add_argument("--model-dir", default=None, help="where the peers' ONNX files are (default ../shared/models)")
    p.add_argument("--shifts", type=parse_int_list, default=[2, 4, 6], help="shifts in pixels (default 2,4,6)")
    p.add_argument("--max-examples", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--json", default=None, help="also write the JSON document here")
    return p.parse_args(argv)


def models(args):
    """``(name, predictor)`` of every model asked for."""
    from hpe_jax.evaluation.inference import ExportPredictor
    from hpe_jax.harness.peers import load_peer

    out = [(peer.spec.name, peer) for peer in (load_peer(p, args.model_dir) for p in args.peers)]
    for arg in args.checkpoint:
        name, sep, path = arg.partition("=")
        predictor = ExportPredictor(path if sep else arg, batch_size=args.batch_size)
        out.append((name if sep else predictor.name, predictor))
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    from hpe_jax.data.folders import iter_folder_records
    from hpe_jax.data.occluder_source import resolve_library
    from hpe_jax.harness.peers import iter_tfds_records

    try:
        if args.dataset_dir:
            records, set_name = iter_folder_records(args.dataset_dir), Path(args.dataset_dir).name
        else:
            library = resolve_library(args.occluder_library)
            records, set_name = iter_tfds_records(args.dataset, args.data_dir, occluder_library=library), args.dataset
        records = in_range(records, args.max_examples)
        chosen = models(args)
        if not chosen:
            raise ValueError("no model: give --peers and/or --checkpoint")
    except (ValueError, FileNotFoundError) as e:  # DataError, PeerError, CheckpointError, a missing folder
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = []
    for name, predictor in chosen:
        rows += shift_rows(name, set_name, predictor, records, args.shifts, args.batch_size)
        print(f"{name}: done", file=sys.stderr, flush=True)
    report("box_shift", rows, COLUMNS, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
