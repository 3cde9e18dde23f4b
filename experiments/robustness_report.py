"""The robustness study's run and outputs (``python -m experiments.robustness``, whose arguments
:mod:`experiments.robustness` parses first): every model on every occlusion level, written per dataset as
Markdown, CSV, JSON, a plot of MAE versus face cover, and per export its reliability plot."""

from __future__ import annotations

import csv
import hashlib
import json
import math
import re
from pathlib import Path

from hpe_jax.evaluation import plotting
from hpe_jax.harness import robustness as rb
from hpe_jax.harness import robustness_tables as rt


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
    stem.with_suffix(".md").write_text(rt.report_markdown(study))
    rows = rt.csv_rows(study)
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({k: _csv_value(v) for k, v in r.items()} for r in rows)
    stem.with_suffix(".json").write_text(json.dumps(rt.study_json(study), indent=1))
    written += [stem.with_suffix(s) for s in (".md", ".csv", ".json")]
    lines, points = rt.curve_lines(study)
    fig = plotting.robustness_curve(
        lines, points, title=f"{study.dataset}: occlusion robustness", path=stem, apart=rt.outliers(lines, points)
    )
    plt.close(fig)
    written += [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    for m in study.models:
        tables = rt.reliability_by_set(study, m.name)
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
    try:
        link.symlink_to(folder, target_is_directory=True)
    except FileExistsError:  # made before, or by a run starting at the same moment: fine if it is this folder
        if not link.is_symlink() or link.resolve() != folder:
            raise rb.RobustnessError(f"{link}: exists and is not a link to {folder}; remove it") from None
    return link.parent, root / "tfds"
