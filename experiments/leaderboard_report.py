"""The leaderboard's run and outputs (``python -m experiments.leaderboard``, whose arguments
:mod:`experiments.leaderboard` parses into a :class:`BoardRequest`): the robustness study of every model on
every protocol (:func:`hpe_jax.harness.robustness.run_study`, the same loop and cache), ranked and written as
Markdown, CSV, JSON and one plot per protocol."""

from __future__ import annotations

import csv
import dataclasses
import datetime
import io
import json
import os
from pathlib import Path

from experiments.robustness_report import folder_manual_dir
from hpe_jax.builds.datasets import HASH_CACHE, source_fingerprint
from hpe_jax.core.fsutil import atomic_write
from hpe_jax.core.machine import cpu_record
from hpe_jax.core.paths import default_data_dir, manual_dir_for
from hpe_jax.data import official
from hpe_jax.data.crop_spec import OFFICIAL_FAMILY
from hpe_jax.data.refs import SYNTHETIC_BUILDERS, DatasetRef
from hpe_jax.evaluation import plotting
from hpe_jax.harness import robustness as rb
from hpe_jax.harness import robustness_tables as rt
from hpe_jax.harness.peers import PEERS, resolve_peer
from hpe_jax.nn.runtime import runtime_record

DEFAULT_DATASETS = ("aflw2000_3d", "biwi_kinect")
SET_METRICS = ("yaw", "pitch", "roll", "mean", "geodesic_mean")
RANKED_BY = "occluded"  # the column whose mean MAE orders the models


@dataclasses.dataclass(frozen=True)
class BoardRequest:
    """What a board is asked for (:mod:`experiments.leaderboard`'s arguments): the models (``NAME=EXPORT``
    checkpoints, built-in peers, spec files), the datasets or a folder of pairs, and how to run them."""

    checkpoint: tuple[str, ...] = ()
    peers: str | None = None  # comma-separated; None: every built-in peer
    peer_spec: tuple[str, ...] = ()
    dataset: tuple[str, ...] | None = None
    dataset_dir: str | None = None
    split: str = "test"
    max_examples: int | None = None
    data_dir: str | None = None
    model_dir: str | None = None
    batch_size: int = 32
    threads: int | None = None
    occluder_library: str | None = None  # resolved by the command (occluder_source.resolve_library)

    def check(self) -> None:
        if self.max_examples is not None and self.max_examples < 1:
            raise rb.RobustnessError(f"--max-examples must be >= 1, got {self.max_examples}")
        if self.batch_size < 1:
            raise rb.RobustnessError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.dataset_dir and self.dataset:
            raise rb.RobustnessError("--dataset-dir is an AFLW2000-style folder: give it or --dataset, not both")


@dataclasses.dataclass
class Protocol:
    """One block of the leaderboard: a dataset's sets (the standard ones or a pre-cropped family)."""

    title: str
    dataset: str
    family: str = ""
    manual_dir: Path | None = None
    data_dir: str | None = None
    tag: str | None = None  # the sets' source fingerprint (cache keys)


@dataclasses.dataclass
class Board:
    protocols: list[tuple[Protocol, rb.Study]]
    skipped: list[str]
    notes: list[str]


def models_of(args: BoardRequest) -> list[rb.ModelRef]:
    """Our exports, the peers (every built-in one unless ``--peers`` names some) and the spec files."""
    peers = args.peers if args.peers is not None else ",".join(sorted(PEERS))
    return rb.unique_names(
        [rb.parse_checkpoint(c) for c in args.checkpoint]
        + rb.parse_peers(peers)
        + rb.parse_peers(",".join(args.peer_spec))
    )


def content_tag(manual_dir: Path | None, data_dir) -> str | None:
    """The fingerprint of the files a real dataset is built from (their bytes, cached by path / size /
    mtime): a cached result is reused only for sets built from the same files."""
    if manual_dir is None or not Path(manual_dir).exists():
        return None
    cache = Path(data_dir) if data_dir else default_data_dir()
    return source_fingerprint(manual_dir, cache / HASH_CACHE)["sha256"][:16]


def official_present(dataset: str, split: str, manual_dir: Path | None) -> bool:
    """Whether every folder of the release's official sets of ``dataset`` is in ``manual_dir``."""
    if manual_dir is None:
        return False
    for _, spec in rb.set_specs(dataset, split, family=OFFICIAL_FAMILY):
        ref = DatasetRef.parse(spec)
        try:
            if official.missing_folders(ref, manual_dir):
                return False
        except ValueError:  # no official layout for this builder
            return False
    return True


def protocols_of(args: BoardRequest, out: Path) -> tuple[list[Protocol], list[str]]:
    """The blocks to evaluate, and a line for each dataset left out (no manual download here)."""
    if args.dataset_dir:
        manual, data_dir = folder_manual_dir(args.dataset_dir, out)
        tag = content_tag(manual / "AFLW2000", data_dir)
        title = f"aflw2000_3d from {Path(args.dataset_dir).name}"
        return [Protocol(title, "aflw2000_3d", manual_dir=manual, data_dir=str(data_dir), tag=tag)], []
    chosen, skipped = [], []
    for d in args.dataset or DEFAULT_DATASETS:
        manual = manual_dir_for(d)
        if d not in SYNTHETIC_BUILDERS and manual is None and args.dataset is None:
            skipped.append(f"{d}: no manual download in $HPE_MANUAL_DIR/{d} (docs/datasets.md)")
            continue
        tag = content_tag(manual, args.data_dir)
        chosen.append(Protocol(d, d, data_dir=args.data_dir, tag=tag))
        if official_present(d, args.split, manual):
            chosen.append(Protocol(f"{d} (official pre-cropped sets)", d, OFFICIAL_FAMILY, None, args.data_dir, tag))
    return chosen, skipped


def run_board(args: BoardRequest, out: Path, log=lambda s: None) -> Board:
    models = models_of(args)
    protocols, skipped = protocols_of(args, out)
    if not protocols:
        raise rb.RobustnessError("no dataset to evaluate: " + "; ".join(skipped))
    evaluator = rb.Evaluator(args.data_dir, batch_size=args.batch_size, peer_dir=args.model_dir, threads=args.threads)
    notes: list[str] = []

    def say(line: str) -> None:
        log(line)
        if line.startswith("note: ") and line not in notes:
            notes.append(line)

    done = []
    for p in protocols:
        study = rb.run_study(
            models,
            p.dataset,
            split=args.split,
            family=p.family,
            max_examples=args.max_examples,
            data_dir=p.data_dir,
            out=out,
            evaluator=evaluator,
            log=say,
            manual_dir=p.manual_dir,
            set_tag=p.tag,
            occluder_library=args.occluder_library,
        )
        done.append((p, study))
    return Board(done, skipped, notes)


# --------------------------------------------------------------------------------------------- figures


def ranked(study: rb.Study) -> list[rb.ModelRef]:
    """The models by mean MAE on the occluded set, best first."""
    return sorted(study.models, key=lambda m: study.results[m.name][RANKED_BY]["metrics"]["mean"])


def ms_per_image(study: rb.Study, model: str) -> float:
    """Wall time per image (ms) over every set of the study, as measured when each result was made."""
    res = study.results[model].values()
    images = sum(r["metrics"]["count"] + r["metrics"]["dropped"] for r in res)
    return 1000.0 * sum(r["seconds"] for r in res) / max(images, 1)


def published_mae(model: rb.ModelRef) -> dict | None:
    """The figure a peer's spec quotes (``yaw``, ``pitch``, ``roll``, ``set``: where), or None."""
    return None if model.is_export else resolve_peer(model.target).published_mae


def published(model: rb.ModelRef) -> str:
    """``yaw / pitch / roll (mean)`` of :func:`published_mae`, or ``–``."""
    pm = published_mae(model)
    if not pm:
        return "–"
    return f"{pm['yaw']:g} / {pm['pitch']:g} / {pm['roll']:g} ({(pm['yaw'] + pm['pitch'] + pm['roll']) / 3:.2f})"


def _table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _f(v: float) -> str:
    return f"{v:.3f}"


def study_block(p: Protocol, study: rb.Study, plot_name: str) -> str:
    cov = rt.coverage(study)
    first = study.results[study.models[0].name]
    count = first[study.sets[0][0]]["metrics"]["count"]
    order = ranked(study)
    cols = [label if label == "clean" else f"{label} ({cov[label]:.0f}%)" for label, _ in study.sets]
    summary = [
        [k + 1, m.name, *(_f(study.results[m.name][label]["metrics"]["mean"]) for label, _ in study.sets)]
        + [f"{ms_per_image(study, m.name):.1f}", published(m)]
        for k, m in enumerate(order)
    ]
    parts = [
        f"## {p.title}",
        "",
        f"{count} in-range examples per set; mean MAE (deg) per set, column = set (mean % of the face covered); "
        f"ranked by the {RANKED_BY} set.",
        "",
        _table(["rank", "model", *cols, "ms / image", "published yaw / pitch / roll (mean)"], summary),
        "",
        *(f"- published, {m.name}: {published_mae(m)['set']}" for m in order if published_mae(m)),
        "",
        f"![MAE against the face covered]({plot_name})",
    ]
    for label, spec in study.sets:
        rows = [[m.name, *(_f(study.results[m.name][label]["metrics"][k]) for k in SET_METRICS)] for m in order]
        parts += [
            "",
            f"### {label}: `{spec}`",
            "",
            _table(["model", "yaw", "pitch", "roll", "mean", "geodesic mean"], rows),
        ]
    return "\n".join(parts)


def machine_line() -> str:
    cpu = cpu_record()
    return (
        f"{cpu['model']} ({', '.join(cpu['vector_extensions'])}), {cpu['cores']} cores, load {os.getloadavg()[0]:.2f}"
    )


def board_markdown(board: Board, command: str, plots: list[str], date: str, machine: str) -> str:
    parts = [
        "# Leaderboard: head pose under occlusion",
        "",
        f"Generated by `{command}` on {date} ({machine}); not edited by hand. Every model sees its own crop "
        "of the same images (the occluder is pasted on the full image before any crop); ms / image is this "
        "machine's wall time per image over all the sets, decoding and cropping included.",
    ]
    if board.notes:
        parts += ["", *(f"- {n[len('note: ') :]}" for n in board.notes)]
    if board.skipped:
        parts += ["", "Left out: " + "; ".join(board.skipped) + "."]
    for (p, study), plot in zip(board.protocols, plots):
        parts += ["", study_block(p, study, plot)]
    return "\n".join(parts) + "\n"


def csv_rows(board: Board) -> list[dict]:
    rows = []
    for p, study in board.protocols:
        cov = rt.coverage(study)
        for rank, m in enumerate(ranked(study), start=1):
            for label, spec in study.sets:
                met = study.results[m.name][label]["metrics"]
                rows.append(
                    {
                        "protocol": p.title,
                        "rank": rank,
                        "model": m.name,
                        "kind": m.kind,
                        "column": label,
                        "set": spec,
                        "covered_pct": round(cov[label], 2),
                        **{k: met[k] for k in (*SET_METRICS, "count", "dropped")},
                        "ms_per_image": round(ms_per_image(study, m.name), 2),
                        "published": published(m),
                        "published_where": (published_mae(m) or {}).get("set", ""),
                    }
                )
    return rows


def write_board(board: Board, out: Path, command: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")  # files only
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    plots = []
    for p, study in board.protocols:
        stem = out / ("leaderboard_" + "".join(c if c.isalnum() else "_" for c in p.title).strip("_"))
        lines, points = rt.curve_lines(study)
        fig = plotting.robustness_curve(
            lines, points, title=f"{p.title}: MAE against the face covered", path=stem, apart=rt.outliers(lines, points)
        )
        plt.close(fig)
        plots.append(stem.name + ".png")
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    machine = machine_line()
    atomic_write(out / "leaderboard.md", board_markdown(board, command, plots, date, machine))
    rows = csv_rows(board)
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write(out / "leaderboard.csv", text.getvalue())
    doc = {
        "command": command,
        "date": date,
        "machine": machine,
        "runtime": runtime_record(),
        "ranked_by": RANKED_BY,
        "skipped": board.skipped,
        "notes": board.notes,
        "protocols": [
            {"title": p.title, "ranking": [m.name for m in ranked(s)], **rt.study_json(s)} for p, s in board.protocols
        ],
    }
    atomic_write(out / "leaderboard.json", json.dumps(doc, indent=1) + "\n")
    return [out / "leaderboard.md", out / "leaderboard.csv", out / "leaderboard.json", *(out / n for n in plots)]
