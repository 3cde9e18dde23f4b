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
import csv
import json
import math
import re
import sys
from pathlib import Path

from hpe_jax import plotting
from hpe_jax import robustness as rb
from hpe_jax.paths import default_workdir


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
    p.add_argument("--suffix", default="", help="config suffix, e.g. _smoke for synthetic_heads/clean_smoke")
    p.add_argument("--split", default="test")
    p.add_argument("--max-examples", type=int, default=None, help="first N examples of each set")
    p.add_argument("--data-dir", default=None, help="TFDS data dir (default $HPE_DATA_DIR or workdir/tfds)")
    p.add_argument("--out", default=None, help="output dir (default <workdir>/robustness)")
    p.add_argument("--model-dir", default=None, help="peer model dir (default $HPE_PEER_DIR or ../shared/models)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads for the peers")
    return p.parse_args(argv)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", text)  # no dots: the plot helpers set the suffix


def _csv_value(v):
    return "" if isinstance(v, float) and math.isnan(v) else v


def write_outputs(study: rb.Study, out: Path) -> list[Path]:
    """The tables (.md/.csv/.json), the robustness plot and one reliability plot per export."""
    import matplotlib

    matplotlib.use("Agg")  # files only
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"robustness_{_slug(study.dataset)}"
    written = []
    stem.with_suffix(".md").write_text(rb.report_markdown(study))
    rows = rb.csv_rows(study)
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({k: _csv_value(v) for k, v in r.items()} for r in rows)
    stem.with_suffix(".json").write_text(json.dumps(rb.study_json(study), indent=1))
    written += [stem.with_suffix(s) for s in (".md", ".csv", ".json")]
    lines, points = rb.curve_lines(study)
    fig = plotting.robustness_curve(lines, points, title=f"{study.dataset}: occlusion robustness", path=stem)
    plt.close(fig)
    written += [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    for m in study.models:
        tables = rb.reliability_by_set(study, m.name)
        if tables:
            path = out / f"reliability_{_slug(study.dataset)}_{_slug(m.name)}"
            fig = plotting.reliability_curve(tables, title=f"{m.name}: error vs uncertainty", path=path)
            plt.close(fig)
            written += [path.with_suffix(".png"), path.with_suffix(".pdf")]
    return written


def main(argv=None) -> int:
    args = _parse_args(sys.argv[1:] if argv is None else argv)
    out = Path(args.out) if args.out else default_workdir() / "robustness"
    try:
        models = (
            [rb.parse_checkpoint(c) for c in args.checkpoint]
            + rb.parse_peers(args.peers)
            + rb.parse_peers(",".join(args.peer_spec))
        )
        if args.max_examples is not None and args.max_examples < 1:
            raise rb.RobustnessError(f"--max-examples must be >= 1, got {args.max_examples}")
        evaluator = rb.Evaluator(
            args.data_dir, batch_size=args.batch_size, peer_dir=args.model_dir, threads=args.threads
        )
        for dataset in args.dataset or ["synthetic_heads"]:
            study = rb.run_study(
                models,
                dataset,
                split=args.split,
                suffix=args.suffix,
                max_examples=args.max_examples,
                data_dir=args.data_dir,
                out=out,
                evaluator=evaluator,
                log=lambda s: print(s, file=sys.stderr, flush=True),
            )
            print(rb.report_markdown(study))
            written = write_outputs(study, out)
            print(
                f"{study.evaluated} evaluated, {study.cache_hits} from the cache; wrote "
                + ", ".join(str(p) for p in written)
            )
    except (ValueError, FileNotFoundError) as e:  # RobustnessError, CheckpointError, DataError
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
