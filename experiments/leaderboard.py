"""A head-pose leaderboard under occlusion: every model on every set of each protocol, ranked.

    python -m experiments.leaderboard [--peers fsanet,whenet,lightweight,tddfa_v2_mb05] [--peer-spec F.toml] \
        [--checkpoint NAME=EXPORT] [--dataset aflw2000_3d --dataset biwi_kinect | --dataset-dir DIR] \
        [--max-examples N] [--out workdir/leaderboard]

Models: the built-in peers (all of them unless ``--peers`` names some), each ``--peer-spec`` file and each
``--checkpoint`` export. Sets, per dataset: clean, occluded and the spoon levels 1-6, plus the official
pre-cropped sets of the release where their folders are present. Each model sees its own crop of the same
occluded images (:mod:`hpe_jax.harness.robustness`). Writes ``leaderboard.md`` (one block per dataset, the
models ranked by the occluded set's mean MAE), ``leaderboard.csv``, ``leaderboard.json`` and one plot per
dataset of MAE against the share of the face covered. Results are cached per (model files' sha256, the
sets' source fingerprint) under ``<out>/cache``: adding a model evaluates only that model.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import shlex
import sys
from pathlib import Path

from experiments.robustness import add_study_arguments


def _parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m experiments.leaderboard", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", action="append", default=[], metavar="[NAME=]PATH", help="our model export")
    p.add_argument(
        "--peers", default=None, help="comma-separated built-in peers or spec files (default: every built-in)"
    )
    p.add_argument("--peer-spec", action="append", default=[], metavar="FILE", help="a peer spec file (repeatable)")
    p.add_argument(
        "--dataset",
        action="append",
        default=None,
        help="builder (repeatable; default aflw2000_3d and biwi_kinect, each where its manual download is present)",
    )
    p.add_argument("--dataset-dir", metavar="DIR", help="a folder of AFLW2000-style image + .mat pairs, as aflw2000_3d")
    add_study_arguments(p, "leaderboard")
    return p.parse_args(argv)


def main(argv=None) -> int:
    """``python -m experiments.leaderboard``: parsed first, so ``--help`` answers before JAX loads."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parse_args(argv)
    from experiments import leaderboard_report as lb  # after parsing: it loads JAX, TFDS and onnxruntime
    from hpe_jax.core.paths import default_workdir

    out = Path(args.out) if args.out else default_workdir() / "leaderboard"
    from hpe_jax.data.occluder_source import resolve_library

    args.occluder_library = resolve_library(args.occluder_library)
    fields = {f.name for f in dataclasses.fields(lb.BoardRequest)}
    req = lb.BoardRequest(**{k: tuple(v) if isinstance(v, list) else v for k, v in vars(args).items() if k in fields})
    try:
        req.check()
        board = lb.run_board(req, out, log=lambda s: print(s, file=sys.stderr, flush=True))
        written = lb.write_board(board, out, shlex.join(["python", "-m", "experiments.leaderboard", *argv]))
    except (ValueError, FileNotFoundError) as e:  # RobustnessError, CheckpointError, DataError, PeerError
        print(f"error: {e}", file=sys.stderr)
        return 2
    # The terminal gets the plots' paths, not Markdown image links.
    print(
        re.sub(
            r"!\[([^]]*)\]\(([^)]+)\)", lambda m: f"plot ({m[1]}): {out / m[2]}", (out / "leaderboard.md").read_text()
        )
    )
    evaluated = sum(s.evaluated for _, s in board.protocols)
    hits = sum(s.cache_hits for _, s in board.protocols)
    print(f"{evaluated} evaluated, {hits} from the cache; wrote " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
