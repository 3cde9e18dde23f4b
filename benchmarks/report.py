"""``docs/performance.md`` from the benchmarks' JSON documents: one current row per figure, each with the
machine, the date and the load it was measured under. History stays in git, not in the page.

    python -m benchmarks.report [JSON or DIR ...] [--out docs/performance.md]

Inputs default to ``docs/benchmarks/*.json`` (the documents behind the page: copy a benchmark's
``--json`` output there to update its rows). When two documents hold a row with the same settings, the
newer one's is kept.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchmarks import sweep_time

REPO = Path(__file__).resolve().parent.parent
DEFAULT_INPUTS = REPO / "docs" / "benchmarks"
DEFAULT_OUT = REPO / "docs" / "performance.md"
MEASUREMENTS = DEFAULT_INPUTS / "measurements.md"  # hand-kept: the figures behind the code's choices

# Per benchmark: the keys that say what a row measured (its settings) and the figures it reports.
LAYOUT = {
    "sweep_time": (sweep_time.SETTINGS, sweep_time.FIGURES),
    "train_step": (
        ("backend", "depth", "size", "batch", "conv_path", "stem", "isolation"),
        ("images_per_s", "best_images_per_s", "ms_per_step", "ratio_jax_torch"),
    ),
    "end_to_end": (
        ("depth", "size", "batch", "loader_threads"),
        ("e2e_images_per_s", "model_images_per_s", "e2e_over_model", "peak_rss_mib"),
    ),
    "teacher_modes": (("mode", "depth", "size", "batch"), ("images_per_s", "ms_per_step", "over_pose_only")),
    "onnx_export": (
        ("depth", "size", "batch"),
        ("max_angle_diff_deg", "jax_images_per_s", "onnxruntime_images_per_s", "ratio_ort_jax"),
    ),
    "face_detectors": (
        ("detector",),
        ("rate <30", "rate 30-60", "rate >60", "rate all", "false boxes/img", "cpu ms/img"),
    ),
    "gpu": (("what", "batch"), ("images_per_s", "mfu", "e2e_over_model")),
    "peer_sessions": (("peer", "setting", "batch", "threads"), ("images_per_s", "best_images_per_s", "over_default")),
    "reproduce": (("way", "part"), ("seconds", "images", "images_per_s", "note")),
    "conv_layers": (
        ("mode", "depth", "size", "batch", "in_hw", "k", "stride", "cin", "cout"),
        ("count", "gflop", "lax_ms", "im2col_ms", "winograd_ms", "best"),
    ),
    "box_shift": (
        ("model", "set", "shift_px"),
        ("shift_pct", "faces", "yaw", "pitch", "roll", "mean", "p95_max", "mae_mean"),
    ),
}
TITLES = {
    "sweep_time": "Default sweeps from nothing (data build, pretraining, cells, compiles), each run `runs` times, with "
    "the PyTorch ResNet-18 / 64 px yardstick measured before, between and after the runs; `scaled_min` = median wall "
    "x median yardstick / 58 img/s, `scaled_range_min` the same at the yardstick's lowest and highest sample",
    "train_step": "Model-only train step, JAX vs PyTorch, batch 32 (each framework in its own process)",
    "reproduce": "`experiments.reproduce` against the official notebook's way (torch + Pillow) on the same fabricated "
    "official AFLW2000 folders (one Hopenet-format ResNet-50, 224 px), end to end and by part (`benchmarks/README.md`)",
    "conv_layers": "Each distinct convolution of the model, alone (conv + ReLU, `--forward`; `gflop` a call): "
    "where an evaluation's forward spends its time, against a float32 matmul's rate; `winograd_ms` the native "
    "kernel a prepared export runs its stride-1 3x3s on (`python -m benchmarks.conv_layers --forward --paths "
    "lax,im2col,winograd`, `docs/official_release.md` section 5)",
    "box_shift": "Mean absolute change of each angle (deg) when the face box and landmarks move `shift_px` left, "
    "right, up or down, against the unshifted prediction; `shift_pct` = the shift / the median box side; "
    "`p95_max` = 95th percentile of each face's largest change; `mae_mean` = the unshifted mean MAE "
    "(`docs/harness.md`, box shifts)",
}


def load_documents(paths) -> list[dict]:
    """Every benchmark document in ``paths`` (files, or folders of ``*.json``); a damaged one is an error
    naming the file."""
    files = []
    for p in map(Path, paths):
        files += sorted(p.glob("*.json")) if p.is_dir() else [p]
    docs = []
    for f in files:
        try:
            doc = json.loads(f.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{f}: not a benchmark document ({e})") from None
        for d in doc.get("documents", [doc]):  # run_all's suite.json holds several
            if isinstance(d, dict) and "benchmark" in d and "rows" in d:
                d["_file"] = f.name
                docs.append(d)
    return docs


def current_rows(docs: list[dict]) -> dict[str, list[tuple[dict, dict]]]:
    """``{benchmark: [(row, machine), ...]}``, one row per settings (the newest document's)."""
    best: dict[tuple, tuple[str, dict, dict]] = {}
    for doc in docs:
        name, machine = doc["benchmark"], doc.get("machine", {})
        keys = LAYOUT.get(name, ((), ()))[0]
        for row in doc["rows"]:
            settings = (name, machine.get("cpu"), *(str(row.get(k)) for k in keys)) if keys else (name, json.dumps(row))
            date = machine.get("date", "")
            if settings not in best or date >= best[settings][0]:
                best[settings] = (date, row, machine)
    out: dict[str, list[tuple[dict, dict]]] = {}
    for (name, *_), (_, row, machine) in sorted(best.items(), key=lambda kv: kv[0]):
        out.setdefault(name, []).append((row, machine))
    return out


def _machine(m: dict) -> str:
    load = f"load {m.get('load_start', '?')}-{m.get('load_end', '?')}" if "load_start" in m else "load not recorded"
    isa = f" ({', '.join(m['vector_extensions'])})" if m.get("vector_extensions") else ""  # AVX-512 or not
    return f"{m.get('cpu', '?')}{isa}, {m.get('cores', '?')} cores, {m.get('date', 'undated')}, {load}"


def render(rows: dict[str, list[tuple[dict, dict]]]) -> str:
    lines = [
        "# Performance",
        "",
        "Generated by `python -m benchmarks.report` from the JSON documents in `docs/benchmarks/` (each "
        "benchmark's `--json` output); every row names its machine, date and load. How each figure is "
        "measured: `benchmarks/README.md`.",
        "",
    ]
    for name, items in rows.items():
        settings, figures = LAYOUT.get(name, (tuple(items[0][0]), ()))
        cols = [*settings, *figures, "machine"]
        lines += [f"## {name}", "", TITLES.get(name, ""), "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for row, machine in items:
            lines.append("| " + " | ".join(str(row.get(c, "–")) for c in cols[:-1]) + f" | {_machine(machine)} |")
        lines.append("")
    if MEASUREMENTS.is_file():
        lines += [MEASUREMENTS.read_text().rstrip("\n"), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.report", description=__doc__.splitlines()[0])
    p.add_argument("inputs", nargs="*", default=[str(DEFAULT_INPUTS)], help="benchmark JSON files or folders")
    p.add_argument("--out", default=str(DEFAULT_OUT))
    args = p.parse_args(argv)
    try:
        docs = load_documents(args.inputs)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not docs:
        print(f"error: no benchmark document in {', '.join(args.inputs)}", file=sys.stderr)
        return 2
    rows = current_rows(docs)
    Path(args.out).write_text(render(rows))
    print(f"wrote {args.out}: {sum(len(v) for v in rows.values())} current rows from {len(docs)} documents")
    return 0


if __name__ == "__main__":
    sys.exit(main())
