"""Exploring sweep results: finding them, tidy rows, per-epoch curves (models run over datasets:
:mod:`hpe_jax.evaluation.studies`).

The notebooks under ``notebooks/`` are short calls into this module, :mod:`hpe_jax.evaluation.studies` and
:mod:`hpe_jax.evaluation.plotting`, so everything here is testable without a notebook. Results come from
the sweep layout of :mod:`experiments.grid` (``<workdir>/<sweep>/plan.json``, ``teacher/``, ``<cell>/metrics.json`` and
``<cell>/model``); dataset names are read from the sweep's ``plan.json`` rather than assumed, so one
notebook serves the ``default``, ``smoke`` and ``paper`` presets.

Tidy rows are plain dicts (no pandas dependency), one per (method, seed, evaluation set)::

    {"sweep", "method", "kind" ("teacher" | "cell" | "peer"), "param", "value", "seed", "set",
     "set_kind" ("occluded" | "clean" | "spoon" | "other"), "level" (spoon level or None),
     "yaw", "pitch", "roll", "mean", "count"}
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from hpe_jax.core.paths import default_data_dir
from hpe_jax.evaluation.metrics import MAE_KEYS, combined_average, in_range_mask, markdown_table  # noqa: F401  (markdown_table: the notebooks call it from here)
from hpe_jax.evaluation.metrics_log import read_jsonl
from hpe_jax.evaluation.results import load_rows, pair_sets, set_kind, teacher_label

ANGLES = MAE_KEYS
SWEEPS = ("alpha_sweep", "beta_sweep", "severity_sweep")
TEACHER_CELL = "teacher"
BASELINE_VALUES = {"beta": 0.0, "alpha": 1.0}  # the swept value that leaves the method unchanged


# ---------------------------------------------------------------------------------------------------
# Finding results.


def sweep_command(sweep: str, only: Sequence[str] = ()) -> str:
    """The command that creates a sweep's results (for error messages)."""
    extra = f" --only {' '.join(only)}" if only else ""
    return f"python -m experiments.{sweep} --preset default{extra}"


def sweep_dir(workdir, sweep: str) -> Path:
    """``<workdir>/<sweep>``, checked to hold a plan; else one error naming the command that creates it."""
    root = Path(workdir) / sweep
    if not (root / "plan.json").is_file():
        raise FileNotFoundError(
            f"no {sweep} results in {Path(workdir)} ({root / 'plan.json'} is missing): "
            f"run `{sweep_command(sweep)} --workdir {workdir}` first"
        )
    return root


def available_sweeps(workdir, names: Sequence[str] = SWEEPS) -> dict[str, Path]:
    """``{sweep name: results dir}`` of the sweeps of ``names`` that exist in ``workdir``; one error naming
    the commands when none does."""
    found = {n: Path(workdir) / n for n in names if (Path(workdir) / n / "plan.json").is_file()}
    if not found:
        commands = " or ".join(f"`{sweep_command(n)} --workdir {workdir}`" for n in names)
        raise FileNotFoundError(f"no sweep results ({', '.join(names)}) in {workdir}: run {commands} first")
    return found


def read_plan(root) -> dict:
    f = Path(root) / "plan.json"
    if not f.is_file():
        raise FileNotFoundError(f"{f} is missing: {Path(root).name} is not a sweep result directory")
    return json.loads(f.read_text())


def eval_sets(root) -> list[str]:
    """The evaluation sets of a sweep, as its plan resolved them (``base.eval_sets``)."""
    return list(read_plan(root)["base"]["eval_sets"])


def data_dir_of(root) -> Path:
    """The TFDS data dir a sweep read (its config's, else ``$HPE_DATA_DIR`` / the default)."""
    d = read_plan(root)["base"].get("data_dir")
    return Path(d) if d else default_data_dir()


def occluded_clean_pair(root) -> tuple[str, str]:
    """The first (occluded, clean) pair of evaluation sets of a sweep."""
    pairs, _ = pair_sets(eval_sets(root))
    if not pairs:
        raise ValueError(f"{root}: no occluded/clean pair among its evaluation sets {eval_sets(root)}")
    _, occ, clean = pairs[0]
    return occ, clean


def model_dir(root, cell: str) -> Path:
    """A cell's (or the teacher's) model export, checked to exist: ``<cell>/seed_<n>/model`` (its first
    seed), ``<cell>/model`` (older layout), or for a teacher row the export it names (the shared
    pretrained stage's, or the imported ``teacher_checkpoint`` it evaluated)."""
    root = Path(root)
    candidates = [root / cell / "model", *sorted((root / cell).glob("seed_*/model"))]
    row = root / cell / "metrics.json"
    rec = json.loads(row.read_text()) if row.is_file() else {}
    if rec.get("pretrained_dir"):
        candidates.append(Path(rec["pretrained_dir"]) / "model")
    if rec.get("config", {}).get("teacher_checkpoint"):
        candidates.append(Path(rec["config"]["teacher_checkpoint"]))
    for d in candidates:
        if (d / "model.json").is_file():
            return d
    raise FileNotFoundError(
        f"{root / cell}: no finished model export: run `{sweep_command(root.name, [cell])}"
        f" --workdir {root.parent}` first"
    )


# ---------------------------------------------------------------------------------------------------
# Training curves: the per-epoch evaluation in each run's metrics.jsonl (``eval_every_epochs``).


def epoch_curve(log) -> dict:
    """One run's evaluation after each epoch, from its training log: ``{"epochs", "occluded", "clean",
    "combined"}`` (average MAE on the first occluded / clean pair of its evaluation sets; combined as in the
    paper's tables). Empty lists when the run evaluated no pair during training."""
    out = {"epochs": [], "occluded": [], "clean": [], "combined": []}
    finished_epoch = 0  # training-window rows carry the 0-based epoch of their last step
    for row in read_jsonl(Path(log)):
        if "eval" not in row:
            if "epoch" in row:
                finished_epoch = int(row["epoch"]) + 1
            continue
        pairs, _ = pair_sets(row["eval"])
        if not pairs:
            continue
        _, occ, clean = pairs[0]
        out["epochs"].append(finished_epoch)
        out["occluded"].append(float(row["eval"][occ]["mean"]))
        out["clean"].append(float(row["eval"][clean]["mean"]))
        out["combined"].append(float(combined_average(row["eval"][occ], row["eval"][clean])["mean"]))
    return out


def training_logs(root) -> list[tuple[str, int | None, Path]]:
    """``(name, seed, metrics.jsonl)`` of every training run behind a sweep's rows: the teacher (its own
    stage, or the shared pretraining stage it is a copy of; an imported teacher has none) and each cell's
    seeds, whether finished or still running."""
    root = Path(root)
    runs = []
    teacher = root / TEACHER_CELL / "metrics.json"
    if teacher.is_file():
        rec = json.loads(teacher.read_text())
        stage = Path(rec["pretrained_dir"]) if rec.get("pretrained_dir") else root / TEACHER_CELL
        runs.append((teacher_label(rec), rec.get("seed"), stage / "metrics.jsonl"))
    runs += [(c["label"], c.get("seed"), root / c["dir"] / "metrics.jsonl") for c in read_plan(root)["cells"]]
    return [r for r in runs if r[2].is_file()]


def epoch_curves(root, min_evaluations: int = 1) -> list[dict]:
    """:func:`epoch_curve` of every run of a sweep that evaluated at least ``min_evaluations`` times during
    training (2: a curve, not a dot), with ``name``, ``seed`` and ``label`` (the name, with the seed where
    the sweep ran several)."""
    curves = [{"name": name, "seed": seed, **epoch_curve(log)} for name, seed, log in training_logs(root)]
    curves = [c for c in curves if len(c["epochs"]) >= max(1, min_evaluations)]
    seeds = {}
    for c in curves:
        seeds.setdefault(c["name"], set()).add(c["seed"])
    for c in curves:
        c["label"] = f"{c['name']}, seed {c['seed']}" if len(seeds[c["name"]]) > 1 else c["name"]
    return curves


def epoch_table(curves: Sequence[dict]) -> tuple[list[dict], list[str]]:
    """``(rows, columns)``: each run's combined average after every epoch, and the relative change of its
    last epoch (the plateau check: a run at its plateau barely moves)."""
    epochs = sorted({e for c in curves for e in c["epochs"]})
    columns = ["run", *[f"epoch {e}" for e in epochs], "last epoch change %"]
    rows = []
    for c in curves:
        row = {"run": c["label"]}
        row.update({f"epoch {e}": v for e, v in zip(c["epochs"], c["combined"])})
        v = c["combined"]
        row["last epoch change %"] = 100.0 * (v[-1] - v[-2]) / v[-2] if len(v) > 1 else None
        rows.append(row)
    return rows, columns


# ---------------------------------------------------------------------------------------------------
# Tidy rows from saved metrics.


def load_sweep(root) -> list[dict]:
    """Every (method, seed, set) MAE of a sweep as tidy rows (see the module docstring)."""
    plan, rows = load_rows(root)
    out = []
    for row in rows:
        for run in row.runs:
            for spec, m in run["eval"].items():
                kind, level = set_kind(spec)
                out.append(
                    {
                        "sweep": plan["sweep"],
                        "method": row.label,
                        "kind": row.kind,
                        "param": plan.get("param"),
                        "value": row.value,
                        "seed": run.get("seed"),
                        "set": spec,
                        "set_kind": kind,
                        "level": level,
                        **{a: float(m[a]) for a in ANGLES},
                        "count": int(m.get("count", 0)),
                    }
                )
    return out


def mean_over_seeds(rows: Iterable[dict]) -> list[dict]:
    """Rows averaged over seeds per (sweep, method, set); adds ``<angle>_std`` (None for one seed) and ``seeds``."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["sweep"], r["method"], r["set"]), []).append(r)
    out = []
    for group in groups.values():
        first = dict(group[0])
        for a in ANGLES:
            vals = [g[a] for g in group]
            first[a] = float(np.mean(vals))
            first[f"{a}_std"] = float(np.std(vals)) if len(vals) > 1 else None
        first["seeds"] = len(group)
        first.pop("seed", None)
        out.append(first)
    return out


def select(rows: Iterable[dict], **where) -> list[dict]:
    """Rows whose fields equal every ``where`` value."""
    return [r for r in rows if all(r.get(k) == v for k, v in where.items())]


def param_curve(root, set_name: str) -> dict:
    """MAE against the swept parameter on one set: ``{"param", "values", "labels", "mean", "std", <angle>}``.

    Cells are ordered by parameter value; teacher and peer rows (no parameter value) are left out.
    ``std`` is over seeds (zeros for one seed).
    """
    rows = mean_over_seeds(r for r in load_sweep(root) if r["set"] == set_name and r["kind"] == "cell")
    if not rows:
        raise ValueError(f"{root}: no finished cell evaluated on {set_name!r}")
    rows.sort(key=lambda r: (r["value"] is None, r["value"]))
    return {
        "param": rows[0]["param"],
        "set": set_name,
        "values": [r["value"] for r in rows],
        "labels": [r["method"] for r in rows],
        "mean": [r["mean"] for r in rows],
        "std": [r["mean_std"] or 0.0 for r in rows],
        **{a: [r[a] for r in rows] for a in ("yaw", "pitch", "roll")},
    }


def curve_table(curves: Sequence[dict]) -> list[dict]:
    """Rows ``{param: value, <curve name>: mean MAE, ...}`` of curves over the same parameter values."""
    param = curves[0]["param"]
    return [
        {param: f"{v:g}", **{c.get("name", c["set"]): c["mean"][i] for c in curves}}
        for i, v in enumerate(curves[0]["values"])
    ]


def compare_runs(root_a, root_b, names: tuple[str, str] = ("A", "B")) -> list[dict]:
    """Two sweeps side by side (:func:`compare_rows` of their rows): two workdirs of one sweep compare cell
    by cell."""
    return compare_rows(load_sweep(root_a), load_sweep(root_b), names)


def seeds_of(root) -> list:
    """The seeds a sweep's cells finished, in order."""
    return sorted({r["seed"] for r in load_sweep(root) if r["kind"] == "cell" and r["seed"] is not None})


def compare_seeds(root, seed_a, seed_b) -> list[dict]:
    """Two seeds of one sweep's cells side by side (:func:`compare_rows`): the seed-to-seed noise that any
    difference between cells must exceed."""
    cells = [r for r in load_sweep(root) if r["kind"] == "cell"]
    return compare_rows(select(cells, seed=seed_a), select(cells, seed=seed_b), (f"seed{seed_a}", f"seed{seed_b}"))


def compare_rows(rows_a: Iterable[dict], rows_b: Iterable[dict], names: tuple[str, str] = ("A", "B")) -> list[dict]:
    """Two sets of rows (:func:`load_sweep`) side by side: one row per (method, set) of either, with
    ``<name>_<angle>`` columns. ``delta_<angle>`` is ``B - A`` where a method (same label) was evaluated on
    the same set in both, else None."""
    na, nb = names
    a = {(r["method"], r["set"]): r for r in mean_over_seeds(rows_a)}
    b = {(r["method"], r["set"]): r for r in mean_over_seeds(rows_b)}
    out = []
    # Sets sorted; methods in their sweeps' order (teacher, then cells by plan), A's first.
    order = {m: i for i, m in enumerate(dict.fromkeys(k[0] for k in [*a, *b]))}
    for key in sorted(set(a) | set(b), key=lambda k: (k[1], order[k[0]])):
        ra, rb = a.get(key), b.get(key)
        row = {"method": key[0], "set": key[1]}
        for a_name in ANGLES:
            va = ra[a_name] if ra else None
            vb = rb[a_name] if rb else None
            row[f"{na}_{a_name}"] = va
            row[f"{nb}_{a_name}"] = vb
            row[f"delta_{a_name}"] = (vb - va) if (va is not None and vb is not None) else None
        out.append(row)
    return out


def baseline_method(rows: Iterable[dict]) -> str:
    """The cell a sweep's others are read against: the one whose swept value is the method without the
    change (:data:`BASELINE_VALUES`: beta 0, the pose loss only; alpha 1, Hopenet's), else the teacher,
    else the first cell."""
    rows = list(rows)
    cells = [r for r in rows if r["kind"] == "cell"]
    base = [r for r in cells if r["param"] in BASELINE_VALUES and r["value"] == BASELINE_VALUES[r["param"]]]
    pick = base or [r for r in rows if r["kind"] == "teacher"] or cells
    if not pick:
        raise ValueError("no cell and no teacher row to compare against")
    return pick[0]["method"]


def deltas_to_baseline(rows: Iterable[dict], baseline: str) -> list[dict]:
    """Each cell's MAE minus ``baseline``'s on the same set (rows of :func:`load_sweep`), paired by seed (a
    baseline of one run, the teacher, pairs with every seed): ``{"method", "set", <angle>, <angle>_std,
    "seeds"}``, the mean and the std over seeds of the difference (None for one seed). Below 0: better."""
    rows = list(rows)
    out = []
    for spec in dict.fromkeys(r["set"] for r in rows):
        here = [r for r in rows if r["set"] == spec]
        base = {r["seed"]: r for r in here if r["method"] == baseline}
        for method in dict.fromkeys(r["method"] for r in here if r["kind"] == "cell" and r["method"] != baseline):
            mine = [r for r in here if r["method"] == method]
            pairs = [(r, base.get(r["seed"]) or (next(iter(base.values())) if len(base) == 1 else None)) for r in mine]
            pairs = [(r, b) for r, b in pairs if b is not None]
            if not pairs:
                continue
            row = {"method": method, "set": spec, "seeds": len(pairs)}
            for a in ANGLES:
                d = [r[a] - b[a] for r, b in pairs]
                row[a], row[f"{a}_std"] = float(np.mean(d)), (float(np.std(d)) if len(d) > 1 else None)
            out.append(row)
    return out


def best_per_set(rows: Iterable[dict], angle: str = "mean") -> dict[str, dict]:
    """The row with the lowest ``angle`` MAE on each set."""
    best: dict[str, dict] = {}
    for r in rows:
        if r["set"] not in best or r[angle] < best[r["set"]][angle]:
            best[r["set"]] = r
    return best
