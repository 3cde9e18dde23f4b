"""Saved sweep results: rows of metrics, the occluded / clean pairing of evaluation sets, Markdown tables.

A sweep directory (written by :mod:`experiments.grid`) holds ``plan.json``, ``teacher/metrics.json``,
``<cell>/[seed_<k>/]metrics.json`` and ``peers/<name>/metrics.json``. :func:`load_rows` reads them into
one :class:`Row` per method (the seeds of a cell together); the tables of :mod:`experiments.tables` and
the notebooks' helpers (:mod:`hpe_jax.analysis`) are built on these rows.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from hpe_jax.data.datasets import DatasetRef
from hpe_jax.evaluate import combined_average

TEACHER_LABEL = "Teacher (Hopenet, clean-trained)"


# ---------------------------------------------------------------------------------------------------
# Pairing occluded / clean evaluation sets.


def set_kind(name: str) -> tuple[str, int | None]:
    """``("occluded" | "clean" | "spoon" | "other", spoon level or None)`` of a result's set name."""
    ref = DatasetRef.try_parse(name)
    return (ref.kind, ref.level) if ref else ("other", None)


def pair_sets(names: Iterable[str]) -> tuple[list[tuple[str, str, str]], list[str]]:
    """``([(dataset label, occluded set, clean set), ...], unpaired sets)``.

    ``<b>/occluded<suffix>:<split>`` pairs with ``<b>/clean<suffix>:<split>``; spoon-level sets are
    neither paired nor unpaired (they have their own table).
    """
    names = list(names)
    pairs, used = [], set()
    for occ in names:
        ref = DatasetRef.try_parse(occ)
        if ref is None or ref.kind != "occluded":
            continue
        clean = str(ref.clean_twin())
        if clean in names:
            pairs.append((ref.display_name, occ, clean))
            used.update((occ, clean))
    return pairs, [n for n in names if n not in used and set_kind(n)[0] != "spoon"]


def severity_levels(names: Iterable[str]) -> list[tuple[int, str]]:
    """``[(level, set name), ...]`` of the spoon-level sets among ``names``, by level."""
    return sorted((set_kind(n)[1], n) for n in names if set_kind(n)[0] == "spoon")


def combined_rows(eval_metrics: dict) -> dict:
    """Combined (occluded + clean) averages for every pair of sets in one cell's metrics."""
    pairs, _ = pair_sets(eval_metrics.keys())
    return {label: combined_average(eval_metrics[o], eval_metrics[c]) for label, o, c in pairs}


# ---------------------------------------------------------------------------------------------------
# Loading results.


@dataclasses.dataclass
class Row:
    label: str
    kind: str  # "teacher" | "cell" | "peer"
    value: float | None  # the swept parameter
    runs: list[dict]  # metrics.json records (one per seed)

    def stat(self, set_name: str, key: str):
        vals = [r["eval"][set_name][key] for r in self.runs if key in r["eval"].get(set_name, {})]
        if not vals:
            return None, None
        return float(np.mean(vals)), (float(np.std(vals)) if len(vals) > 1 else None)


def load_rows(root) -> tuple[dict, list[Row]]:
    """``(plan, rows)`` of a sweep directory: the teacher (when the plan shows it), each cell, each peer."""
    root = Path(root)
    plan_file = root / "plan.json"
    if not plan_file.is_file():
        raise FileNotFoundError(f"{root}: no plan.json — run a sweep first, e.g. python -m experiments.alpha_sweep")
    plan = json.loads(plan_file.read_text())
    rows: list[Row] = []
    if plan.get("teacher_row") and (root / "teacher" / "metrics.json").exists():
        rows.append(Row(TEACHER_LABEL, "teacher", None, [json.loads((root / "teacher" / "metrics.json").read_text())]))
    by_cell: dict[str, Row] = {}
    for c in plan["cells"]:
        f = root / c["dir"] / "metrics.json"
        if not f.exists():
            continue
        row = by_cell.setdefault(c["name"], Row(c["label"], "cell", c.get("value"), []))
        row.runs.append(json.loads(f.read_text()))
    rows.extend(by_cell.values())
    for f in sorted((root / "peers").glob("*/metrics.json")):
        rec = json.loads(f.read_text())
        rows.append(Row(rec.get("label", f.parent.name), "peer", None, [rec]))
    return plan, rows


# ---------------------------------------------------------------------------------------------------
# Markdown.


MAE_COLUMNS = ("model", "set", "yaw", "pitch", "roll", "mean", "geodesic_mean", "geodesic_median", "count", "dropped")
MAE_HEADER = ("model", "set", "yaw", "pitch", "roll", "mean", "geodesic mean", "geodesic median", "count", "dropped")
# ^ the per-model, per-set table of python -m hpe_jax.evaluate and hpe_jax.peers evaluate (markdown_table)


def format_cell(value, digits: int = 2) -> str:
    """A table cell: floats rounded to ``digits``, None as '–', anything else as text."""
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(rows: Sequence[Mapping], columns: Sequence, digits: int = 2, *,
                   header: Sequence[str] | None = None) -> str:
    """A Markdown table of ``columns`` (keys) of ``rows`` (see :func:`format_cell`; text cells as given),
    headed by ``header`` (default: the keys)."""
    header = [str(c) for c in columns] if header is None else list(header)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(format_cell(r.get(c), digits) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"
