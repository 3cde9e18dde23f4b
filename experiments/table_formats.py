"""A table of results (:class:`Table`: this run's rows with their seeds' spread, the paper's rows) and
its renderings: Markdown, the terminal's aligned text in at most 100 columns, LaTeX, CSV."""

from __future__ import annotations

import csv
import dataclasses
import io
import textwrap

from hpe_jax.evaluation.metrics import markdown_table
from hpe_jax.evaluation.results import TEACHER_LABELS

DIGITS = 3  # as in the paper
PAPER = " (paper)"
PAPER_TEACHER = "Hopenet"  # the paper's name of the teacher row
PAPER_ROWS_NOTE = " Rows marked (paper): the paper's published numbers; the others: this run."
PAPER_COLUMN_NOTE = " Paper: the paper's combined average for the row (its every column is in the files)."
TERMINAL_WIDTH = 100  # what a sweep prints fits a terminal; the files keep every column


@dataclasses.dataclass
class Table:
    name: str
    title: str
    groups: list[tuple[str, list[str]]]  # (group title, column titles)
    rows: list[tuple[str, list[float | None], list[float | None]]]  # (label, means, stds)
    notes: str = ""
    reference: list[tuple[str, list[float | None]]] = dataclasses.field(default_factory=list)  # the paper's rows
    summary: list[tuple[int, str]] | None = None  # the (column, short title)s printed on a terminal; None: all

    def all_rows(self) -> list[tuple[str, list[float | None], list[float | None], bool]]:
        """This run's rows, then the reference rows: ``(label, means, stds, is_reference)``."""
        return [(*r, False) for r in self.rows] + [
            (label, means, [None] * len(means), True) for label, means in self.reference
        ]

    def best(self) -> list[float | None]:
        """Per column, the lowest mean to bold; None (no winner) when seeds' stds exist and it does not
        beat the second lowest by more than the larger std of the two."""
        cols = list(zip(*[list(zip(r[1], r[2])) for r in self.rows])) if self.rows else []
        out = []
        for col in cols:
            ranked = sorted((m, s) for m, s in col if m is not None)
            if not ranked:
                out.append(None)
                continue
            (m1, s1), rest = ranked[0], ranked[1:]
            if rest and (s1 is not None or rest[0][1] is not None):
                m2, s2 = rest[0]
                if m2 - m1 <= max(s1 or 0.0, s2 or 0.0):
                    m1 = None
            out.append(m1)
        return out


def _fmt(mean, std, bold=False, tex=False):
    if mean is None:
        return "–"
    s = f"{mean:.{DIGITS}f}" + (f" ± {std:.{DIGITS}f}" if std is not None else "")
    if tex and std is not None:
        s = f"{mean:.{DIGITS}f} $\\pm$ {std:.{DIGITS}f}"
    if bold:
        return f"\\textbf{{{s}}}" if tex else f"**{s}**"
    return s


def _is_best(m, b, t: Table, ref: bool) -> bool:
    return not ref and m is not None and b is not None and abs(m - b) < 1e-9 and len(t.rows) > 1


def to_markdown(t: Table) -> str:
    cols = [f"{g} {c}".strip() for g, cs in t.groups for c in cs]
    best = t.best()
    rows = []
    for label, means, stds, ref in t.all_rows():
        cells = [_fmt(m, s, bold=_is_best(m, b, t, ref)) for m, s, b in zip(means, stds, best)]
        rows.append(dict(enumerate([label, *cells])))
    table = markdown_table(rows, range(len(cols) + 1), header=["Method", *cols])
    out = [f"### {t.title}", "", table.rstrip("\n")]
    if t.notes:
        out += ["", t.notes]
    return "\n".join(out) + "\n"


def to_text(t: Table, width: int = TERMINAL_WIDTH) -> str:
    """An aligned plain-text table of the summary columns, at most ``width`` wide: with the seeds'
    stds where they fit, else the means alone (the files keep both)."""
    titles = [f"{g} {c}".strip() for g, cs in t.groups for c in cs]
    summary = t.summary if t.summary is not None else list(enumerate(titles))
    cols = [i for i, _ in summary]
    best = t.best()

    # On a terminal the paper's rows become one column (its combined average) beside this run's.
    paper = paper_column(t, cols) if summary and summary[-1][1] == "Combined" else {}

    def render(with_std: bool) -> list[str]:
        grid = [["Method", *(title for _, title in summary), *(["Paper"] if paper else [])]]
        for label, means, stds, ref in t.all_rows() if not paper else [(*r, False) for r in t.rows]:
            cells = []
            for i in cols:
                cell = _fmt(means[i], stds[i] if with_std else None)
                cells.append(cell + ("*" if _is_best(means[i], best[i], t, ref) else ""))
            grid.append([label, *cells, *([_fmt(paper.get(label), None)] if paper else [])])
        widths = [max(len(r[j]) for r in grid) for j in range(len(grid[0]))]
        lines = [
            "  ".join(c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(r, widths))).rstrip()
            for r in grid
        ]
        return [lines[0], "-" * max(map(len, lines)), *lines[1:]]

    lines, dropped = render(with_std=True), False
    if max(map(len, lines)) > width:
        lines, dropped = render(with_std=False), any(s is not None for _, _, stds, _ in t.all_rows() for s in stds)
    wrap = lambda text: textwrap.wrap(text, width) or [""]  # noqa: E731
    out = [*wrap(t.title), "", *lines]
    if t.rows and len(t.rows) > 1:
        out.append(
            "* lowest in its column" + ("; means over the seeds (their stds are in the files)" if dropped else "")
        )
    if t.notes:
        notes = (
            t.notes.replace(PAPER_ROWS_NOTE, PAPER_COLUMN_NOTE if paper else PAPER_ROWS_NOTE)
            .replace("**", "")
            .replace("`", "")
            .replace("bold marks", "* marks")
            .replace("bolds only", "stars only")
        )
        out += ["", *wrap(notes)]
    return "\n".join(out) + "\n"


def paper_column(t: Table, cols: list[int]) -> dict[str, float | None]:
    """``{row label: the paper's value of the table's last summary column (the combined average)}`` for the
    rows the paper has (the teacher row: the paper's "Hopenet"); empty when the table has no paper rows."""
    if not t.reference or not cols:
        return {}
    published = {label.removesuffix(PAPER): means[cols[-1]] for label, means in t.reference}
    return {label: published.get(PAPER_TEACHER if label in TEACHER_LABELS else label) for label, _, _ in t.rows}


def to_latex(t: Table) -> str:
    ncols = sum(len(cs) for _, cs in t.groups)
    best = t.best()
    head1 = " & ".join(
        f"\\multicolumn{{{len(cs)}}}{{c}}{{{g}}}" if g else " & ".join([""] * len(cs)) for g, cs in t.groups
    )
    head2 = " & ".join(c for _, cs in t.groups for c in cs)
    lines = [
        f"% {t.title}",
        "\\begin{tabular}{l" + "c" * ncols + "}",
        "\\toprule",
        f" & {head1} \\\\",
        f"Method & {head2} \\\\",
        "\\midrule",
    ]
    for label, means, stds, ref in t.all_rows():
        cells = [_fmt(m, s, bold=_is_best(m, b, t, ref), tex=True) for m, s, b in zip(means, stds, best)]
        lines.append(label.replace("β", "$\\beta$").replace("α", "$\\alpha$") + " & " + " & ".join(cells) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}"]
    return "\n".join(lines) + "\n"


def to_csv(t: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    cols = [f"{g} {c}".strip() for g, cs in t.groups for c in cs]
    w.writerow(["method"] + [x for c in cols for x in (c, c + " std")])
    for label, means, stds, _ in t.all_rows():
        w.writerow(
            [label]
            + [
                x
                for m, s in zip(means, stds)
                for x in ("" if m is None else f"{m:.4f}", "" if s is None else f"{s:.4f}")
            ]
        )
    return buf.getvalue()
