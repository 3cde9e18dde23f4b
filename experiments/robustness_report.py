"""The robustness study's run and outputs (``python -m experiments.robustness``, whose arguments
:mod:`experiments.robustness` parses first): every model on every occlusion level, written per dataset as
Markdown, CSV, JSON, a plot of MAE versus face cover, and per export its reliability plot."""

from __future__ import annotations

import csv
import hashlib
import json
import math
import re
import sys
from pathlib import Path

from hpe_jax.core.paths import default_workdir
from hpe_jax.evaluation import plotting
from hpe_jax.harness import robustness as rb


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


def folder_manual_dir(dataset_dir, out: Path) -> tuple[Path, Path]:
    """``(manual dir, data dir)`` for building the AFLW2000 sets from a folder of pairs: the folder linked as
    ``<out>/folders/<name>/AFLW2000`` (the builder's release layout), built into ``<out>/folders/<name>/tfds``
    (never over the builds of $HPE_MANUAL_DIR's release)."""
    folder = Path(dataset_dir).resolve()
    if not folder.is_dir() or not any(folder.glob("*.mat")):
        raise rb.RobustnessError(f"--dataset-dir {dataset_dir}: not a folder of image + .mat pairs")
    root = out / "folders" / f"{folder.name}-{hashlib.sha256(str(folder).encode()).hexdigest()[:8]}"
    link = root / "manual" / "AFLW2000"
    link.parent.mkdir(parents=True, exist_ok=True)
    if not link.is_symlink():
        link.symlink_to(folder, target_is_directory=True)
    return link.parent, root / "tfds"


def run_cli(args) -> int:
    """The command once its arguments are parsed (:mod:`experiments.robustness`)."""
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
