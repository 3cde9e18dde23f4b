"""Every model on every occlusion level: our exports and the peers on clean, occluded and spoon levels 1-6.

    python -m experiments.robustness --checkpoint teacher=W/teacher/model --checkpoint lsr=W/student/model \
        --peers fsanet,whenet,lightweight [--peer-spec my_model.toml] [--dataset synthetic_heads] \
        [--suffix _smoke] [--split test] \
        [--max-examples N] [--data-dir D] [--out workdir/robustness]

Each model uses its own crop (our exports: their export's evaluation crop; peers: their crop rule) on the
same occluded images (the occluder is pasted on the full image at build time). Writes, per dataset,
``robustness_<dataset>.{md,csv,json}``, the plot ``robustness_<dataset>.{png,pdf}`` (mean MAE versus %
of face covered, one line per model) and, per export, ``reliability_<dataset>_<model>.{png,pdf}``
(error versus predicted-std deciles, clean vs occluded). Results are cached per (model, set) under
``<out>/cache``: rerunning with one more model evaluates only that one.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hpe_jax.cli import add_occluder_argument, positive_int


def _parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m experiments.robustness", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="[NAME=]PATH",
        help="one of our model exports (repeatable); NAME labels its row",
    )
    p.add_argument(
        "--peers", default="", help="comma-separated peers: shipped names (fsanet,whenet,lightweight) or spec files"
    )
    p.add_argument(
        "--peer-spec",
        action="append",
        default=[],
        metavar="FILE",
        help="a peer spec file (.json / .toml) for your own ONNX model (repeatable)",
    )
    p.add_argument(
        "--dataset",
        action="append",
        default=None,
        help="builder name (repeatable): synthetic_heads (default, built on first use), aflw2000_3d, "
        "biwi_kinect (built from $HPE_MANUAL_DIR/<builder>)",
    )
    p.add_argument(
        "--dataset-dir",
        metavar="DIR",
        help="a folder of AFLW2000-style imageNNNNN.jpg + .mat pairs: its clean, occluded and spoon-level sets "
        "are built from it (as aflw2000_3d, pasting the occluder library) instead of $HPE_MANUAL_DIR's",
    )
    p.add_argument(
        "--suffix",
        default=None,
        help="config suffix, e.g. _smoke for synthetic_heads/clean_smoke (default: the one the checkpoints were "
        "evaluated on, else none)",
    )
    add_study_arguments(p, "robustness")
    return p.parse_args(argv)


def add_study_arguments(p: argparse.ArgumentParser, out_name: str) -> None:
    """What every study over sets takes (this one and :mod:`experiments.leaderboard`): the split, the cap,
    where the data, the outputs and the peers' files are, the batch and onnxruntime's threads."""
    p.add_argument("--split", default="test")
    p.add_argument("--max-examples", type=int, default=None, help="first N examples of each set")
    p.add_argument("--data-dir", default=None, help="TFDS data dir (default $HPE_DATA_DIR or workdir/tfds)")
    p.add_argument("--out", default=None, help=f"output dir (default <workdir>/{out_name})")
    p.add_argument("--model-dir", default=None, help="peer model dir (default $HPE_PEER_DIR or ../shared/models)")
    p.add_argument(
        "--batch-size", type=positive_int, default=32, help="images per forward (the figures do not depend on it)"
    )
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads for the peers")
    add_occluder_argument(p)


def main(argv=None) -> int:
    """``python -m experiments.robustness``: parsed first, so ``--help`` answers before JAX loads."""
    args = _parse_args(sys.argv[1:] if argv is None else argv)
    from experiments.robustness_report import folder_manual_dir, write_outputs  # after parsing: JAX, TFDS, ORT
    from hpe_jax.core.paths import default_workdir
    from hpe_jax.data.occluder_source import resolve_library
    from hpe_jax.harness import robustness as rb
    from hpe_jax.harness import robustness_tables as rt

    out = Path(args.out) if args.out else default_workdir() / "robustness"
    try:
        models = (
            [rb.parse_checkpoint(c) for c in args.checkpoint]
            + rb.parse_peers(args.peers)
            + rb.parse_peers(",".join(args.peer_spec))
        )
        if args.max_examples is not None and args.max_examples < 1:
            raise rb.RobustnessError(f"--max-examples must be >= 1, got {args.max_examples}")
        if args.batch_size < 1:
            raise rb.RobustnessError(f"--batch-size must be >= 1, got {args.batch_size}")
        evaluator = rb.Evaluator(
            args.data_dir, batch_size=args.batch_size, peer_dir=args.model_dir, threads=args.threads
        )
        manual_dir, data_dir = folder_manual_dir(args.dataset_dir, out) if args.dataset_dir else (None, args.data_dir)
        if args.dataset_dir and args.dataset and args.dataset != ["aflw2000_3d"]:
            raise rb.RobustnessError("--dataset-dir is an AFLW2000-style folder: give no --dataset, or aflw2000_3d")
        for dataset in (["aflw2000_3d"] if args.dataset_dir else args.dataset) or ["synthetic_heads"]:
            suffix = args.suffix if args.suffix is not None else rb.matching_suffix(models, dataset)
            study = rb.run_study(
                models,
                dataset,
                split=args.split,
                suffix=suffix,
                max_examples=args.max_examples,
                data_dir=data_dir,
                out=out,
                evaluator=evaluator,
                log=lambda s: print(s, file=sys.stderr, flush=True),
                manual_dir=manual_dir,
                occluder_library=resolve_library(args.occluder_library),
            )
            print(rt.report_markdown(study))
            written = write_outputs(study, out)
            print(
                f"{study.evaluated} evaluated, {study.cache_hits} from the cache; wrote " + ", ".join(map(str, written))
            )
    except (ValueError, FileNotFoundError) as e:  # RobustnessError, CheckpointError, DataError
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
