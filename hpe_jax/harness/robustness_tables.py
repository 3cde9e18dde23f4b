"""A robustness study's tables, rows and curves (:mod:`hpe_jax.harness.robustness` runs the study): the mean MAE
and geodesic error per (model, set), our exports' bin uncertainty, the face coverage of each spoon level, the
flat CSV rows, the JSON and the plotting inputs."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from hpe_jax.evaluation.metrics import markdown_table
from hpe_jax.harness.robustness import Study


def coverage(study: Study) -> dict[str, float]:
    """Mean % of face pixels covered per column (the same examples for every model; the first model's)."""
    first = study.results[study.models[0].name]
    return {label: 100.0 * first[label]["occluded_fraction"] for label, _ in study.sets}


def column_headers(study: Study) -> list[str]:
    cov = coverage(study)
    return [label if label == "clean" else f"{label} ({cov[label]:.0f}%)" for label, _ in study.sets]


def metric_rows(study: Study, metric: str = "mean") -> list[list]:
    """``[[model, value per column...]]`` of one metric (``mean`` MAE, ``geodesic_mean``...)."""
    return [
        [m.name] + [study.results[m.name][label]["metrics"][metric] for label, _ in study.sets] for m in study.models
    ]


def uncertainty_rows(study: Study) -> list[list]:
    """``[[export, "std / rho" per column...]]``: mean predicted std (deg) and Spearman rho (std vs error)."""
    rows = []
    for m in study.models:
        if not m.is_export:
            continue
        cells = []
        for label, _ in study.sets:
            u = study.results[m.name][label].get("uncertainty")
            cells.append(f"{u['std_mean']:.2f} / {u['spearman']['mean']['rho']:.2f}" if u else "-")
        rows.append([m.name] + cells)
    return rows


def markdown(header: Sequence[str], rows: Sequence[Sequence], digits: int = 2) -> str:
    """List rows as a Markdown table (:func:`hpe_jax.evaluation.metrics.markdown_table`)."""
    return markdown_table([dict(enumerate(r)) for r in rows], range(len(header)), digits, header=header).rstrip("\n")


def report_markdown(study: Study) -> str:
    """The tables of one study: mean MAE, geodesic mean and (our exports) uncertainty."""
    header = ["model"] + column_headers(study)
    count = study.results[study.models[0].name][study.sets[0][0]]["metrics"]["count"]
    parts = [
        f"## {study.dataset}: mean MAE (deg), column = set (mean % of face covered), {count} examples per set",
        markdown(header, metric_rows(study, "mean")),
        f"\n## {study.dataset}: geodesic error, mean (deg)",
        markdown(header, metric_rows(study, "geodesic_mean")),
    ]
    unc = uncertainty_rows(study)
    if unc:
        parts += [
            f"\n## {study.dataset}: uncertainty of our exports, mean predicted std (deg) / Spearman rho "
            "(std vs absolute error)",
            markdown(header, unc),
        ]
    return "\n".join(parts) + "\n"


def csv_rows(study: Study) -> list[dict]:
    """One flat row per (model, set): every metric, the coverage and the uncertainty summary."""
    rows = []
    for m in study.models:
        for label, spec in study.sets:
            r = study.results[m.name][label]
            row = {
                "model": m.name,
                "kind": m.kind,
                "column": label,
                "set": spec,
                "covered_pct": 100.0 * r["occluded_fraction"],
                **r["metrics"],
            }
            u = r.get("uncertainty")
            row["std_mean"] = u["std_mean"] if u else ""
            row["entropy_mean"] = u["entropy_mean"] if u else ""
            row["spearman_rho"] = u["spearman"]["mean"]["rho"] if u else ""
            rows.append(row)
    return rows


def study_json(study: Study) -> dict:
    """Everything of a study (per-sample ids left out) for ``robustness_<dataset>.json``."""
    results = {
        name: {label: {k: v for k, v in r.items() if k != "ids"} for label, r in per_set.items()}
        for name, per_set in study.results.items()
    }
    return {
        "dataset": study.dataset,
        "sets": [{"column": c, "set": s} for c, s in study.sets],
        "models": [dataclasses.asdict(m) for m in study.models],
        "coverage_pct": coverage(study),
        "occluder_library": study.occluder_library,
        "results": results,
    }


def curve_lines(study: Study, metric: str = "mean") -> tuple[dict, dict]:
    """For :func:`hpe_jax.evaluation.plotting.robustness_curve`: per model the (coverage %, metric) points of clean
    and L1..L6, and the separate point of the mixed-occluder set."""
    cov = coverage(study)
    lines, points = {}, {}
    for m in study.models:
        res = study.results[m.name]
        lines[m.name] = [(cov[label], res[label]["metrics"][metric]) for label, _ in study.sets if label != "occluded"]
        if "occluded" in res:
            points[m.name] = (cov["occluded"], res["occluded"]["metrics"][metric])
    return lines, points


def outliers(lines: dict, points: dict | None = None, ratio: float = 1.5) -> list[str]:
    """The models drawn apart from the others (:func:`curve_lines` output): those whose every error is at
    least ``ratio`` times every error of at least two other models, so that an 18 deg model does not squeeze
    four 5 deg peers into the bottom of one axis. Empty when no such gap exists."""
    errors = {m: [e for _, e in xy] + ([points[m][1]] if points and m in points else []) for m, xy in lines.items()}
    order = sorted(errors, key=lambda m: max(errors[m]))
    for k in range(2, len(order)):
        below, above = order[:k], order[k:]
        if min(min(errors[m]) for m in above) >= ratio * max(max(errors[m]) for m in below):
            return above
    return []


def reliability_by_set(study: Study, model: str, columns: Sequence[str] = ("clean", "occluded")) -> dict:
    """``{"<model>, <column>": reliability table}`` for :func:`hpe_jax.evaluation.plotting.reliability_curve`."""
    return {
        f"{model}, {c}": study.results[model][c]["uncertainty"]["reliability"]
        for c in columns
        if "uncertainty" in study.results[model].get(c, {})
    }
