"""Matplotlib figures of the paper's kind, from :mod:`hpe_jax.evaluation.analysis` outputs.

Every function draws into ``ax`` (or a new figure) and returns the figure, so notebooks show them and
scripts can ``fig.savefig(...)``. Nothing here computes results; see :mod:`hpe_jax.evaluation.analysis`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hpe_jax.evaluation.analysis import ANGLES
from hpe_jax.evaluation.drawing import draw_axis
from hpe_jax.evaluation.studies import OUT_OF_RANGE, YAW_EDGES, yaw_range_labels, yaw_range_names

ANGLE_TITLES = {"yaw": "Yaw", "pitch": "Pitch", "roll": "Roll", "mean": "Avg"}
LEGEND_FONT = 9  # legible beside 10-pt tick labels
BIN_WORDS = {3: "tercile", 4: "quartile", 5: "quintile", 10: "decile"}
# Diverging colours: strong left turn to strong right turn, frontal in the middle (as Figs. 9-10).
YAW_COLOURS = ("#2166ac", "#67a9cf", "#999999", "#ef8a62", "#b2182b")


def _plt():
    import matplotlib.pyplot as plt

    return plt


def _legend_beside(ax) -> None:
    """The legend right of the axes (at a legible size it would cover lines inside them), the figure widened
    by the legend's width, so the layout does not squeeze the axes to make room for it."""
    legend = ax.legend(fontsize=LEGEND_FONT, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig = ax.figure
    fig.set_size_inches(fig.get_figwidth() + legend.get_window_extent().width / fig.dpi + 0.1, fig.get_figheight())


def _axes(ax, figsize):
    if ax is not None:
        return ax.figure, ax
    fig, ax = _plt().subplots(figsize=figsize)
    return fig, ax


def bar_delta(rows: Sequence[dict], baseline: str, title: str = "", ax=None):
    """Grouped bars, one group per angle (yaw, pitch, roll, avg), one bar per method: its MAE minus
    ``baseline``'s (:func:`hpe_jax.evaluation.analysis.deltas_to_baseline`), the seed std of the difference
    as error bars. Tenths of a degree show, which bars of whole MAEs on a 0-25 deg axis hide."""
    fig, ax = _axes(ax, (7, 3.4))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(ANGLES))
    for i, method in enumerate(methods):
        r = next(r for r in rows if r["method"] == method)
        err = [r.get(f"{a}_std") for a in ANGLES]
        err = None if all(e is None for e in err) else [e or 0.0 for e in err]  # one seed: no bars, not 0
        offset = (i - (len(methods) - 1) / 2) * width
        ax.bar(x + offset, [r[a] for a in ANGLES], width, yerr=err, capsize=2, label=method)
    ax.axhline(0.0, color="k", linewidth=0.8)
    ax.set_xticks(x, [ANGLE_TITLES[a] for a in ANGLES])
    ax.set_ylabel(f"MAE - {baseline} (deg)\nbelow 0: better")
    ax.set_title(title)
    _legend_beside(ax)
    fig.tight_layout()
    return fig


def param_curves(curves: Sequence[dict], ax=None, title: str = ""):
    """Average MAE against the swept parameter, one line per curve (e.g. the occluded and the clean set).

    Parameter values are placed evenly with their values as tick labels: beta's 0.99 / 0.999 / 1 would
    overlap on a linear axis and 0 has no logarithm.
    """
    fig, ax = _axes(ax, (5, 3.2))
    values = curves[0]["values"]
    x = np.arange(len(values))
    for c in curves:
        if c["values"] != values:
            raise ValueError(f"curves over different parameter values: {values} vs {c['values']}")
        ax.errorbar(x, c["mean"], yerr=c["std"], marker="o", capsize=3, label=c.get("name", c["set"]))
    ax.set_xticks(x, [f"{v:g}" if v is not None else "?" for v in values])
    ax.set_xlabel(curves[0]["param"])
    ax.set_ylabel("average MAE (deg)")
    ax.set_title(title)
    _legend_beside(ax)
    fig.tight_layout()
    return fig


def epoch_curves(curves: Sequence[dict], ax=None, title: str = "", key: str = "combined"):
    """Average MAE after each training epoch, one line per run (:func:`hpe_jax.evaluation.analysis.epoch_curves`)."""
    fig, ax = _axes(ax, (5, 3.2))
    for c in curves:
        ax.plot(c["epochs"], c[key], marker="o", label=c["label"])
    ax.set_xticks(sorted({e for c in curves for e in c["epochs"]}))
    ax.set_xlabel("epoch (of each run's own training)")
    ax.set_ylabel(f"{key} average MAE (deg)")
    ax.set_title(title)
    _legend_beside(ax)
    fig.tight_layout()
    return fig


def tsne_scatter(xy: np.ndarray, yaw, ax=None, title: str = "", edges: Sequence[float] = YAW_EDGES):
    """A 2-D map coloured by yaw range (the paper's Figs. 9-10)."""
    fig, ax = _axes(ax, (4, 4))
    labels = yaw_range_labels(yaw, edges)
    names = yaw_range_names(edges)
    colours = YAW_COLOURS if len(names) == len(YAW_COLOURS) else [None] * len(names)
    for k, (name, colour) in enumerate(zip(names, colours)):
        sel = labels == k
        if sel.any():
            ax.scatter(xy[sel, 0], xy[sel, 1], s=10, c=colour, label=f"yaw {name}")
    if (labels == OUT_OF_RANGE).any():
        sel = labels == OUT_OF_RANGE
        ax.scatter(xy[sel, 0], xy[sel, 1], s=10, c="k", marker="x", label="yaw out of range")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=LEGEND_FONT - 1, loc="best")
    return fig


def tsne_grid(maps: Sequence[tuple[str, np.ndarray, np.ndarray]], ncols: int = 2):
    """Several maps ``(title, xy, yaw)`` in a grid."""
    plt = _plt()
    nrows = -(-len(maps) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4 * ncols, 4 * nrows), squeeze=False)
    for ax, (title, xy, yaw) in zip(axes.flat, maps):
        tsne_scatter(xy, yaw, ax=ax, title=title)
    for ax in list(axes.flat)[len(maps) :]:
        ax.axis("off")
    fig.tight_layout()
    return fig


def severity_curve(rows: Sequence[dict], angle: str = "mean", ax=None, title: str = "Occlusion severity"):
    """MAE per spoon level, one line per method; x is the mean face coverage (%) when known."""
    fig, ax = _axes(ax, (5, 3.2))
    with_cover = all(r.get("covered_pct") is not None for r in rows)
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = sorted((r for r in rows if r["method"] == method), key=lambda r: r["level"])
        x = [r["covered_pct"] if with_cover else r["level"] for r in mine]
        ax.plot(x, [r[angle] for r in mine], marker="o", label=method)
    ax.set_xlabel("face pixels covered by the spoon (%)" if with_cover else "spoon level")
    ax.set_ylabel(f"{ANGLE_TITLES.get(angle, angle)} MAE (deg)")
    ax.set_title(title)
    _legend_beside(ax)
    fig.tight_layout()
    return fig


def image_grid(images: Sequence[np.ndarray], titles: Sequence[str] = (), ncols: int = 6, size: float = 1.8):
    """Images (RGB uint8) in a grid with optional small titles."""
    plt = _plt()
    nrows = max(1, -(-len(images) // ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(size * ncols, size * nrows + 0.3), squeeze=False)
    for i, ax in enumerate(axes.flat):
        ax.axis("off")
        if i < len(images):
            ax.imshow(images[i])
            if i < len(titles):
                ax.set_title(titles[i], fontsize=8)
    fig.tight_layout()
    return fig


def severity_examples_grid(examples: Sequence[dict]):
    """The same faces per spoon level (columns: levels), titled with the covered fraction."""
    levels = sorted({e["level"] for e in examples})
    faces = list(dict.fromkeys(e["index"] for e in examples))
    by_key = {(e["index"], e["level"]): e for e in examples}
    ordered = [by_key[(i, lvl)] for i in faces for lvl in levels]
    titles = [f"L{e['level']}: {100 * e['occluded_fraction']:.0f}% covered" for e in ordered]
    return image_grid([e["image"] for e in ordered], titles, ncols=len(levels))


def with_axes(image: np.ndarray, angles) -> np.ndarray:
    """A copy of ``image`` with the 3-D pose axes of ``angles`` (yaw, pitch, roll) drawn at its centre."""
    yaw, pitch, roll = (float(a) for a in angles)
    return draw_axis(image, yaw, pitch, roll, size=image.shape[0] / 3)


def prediction_pairs_grid(pairs: Sequence[dict], n: int = 8):
    """Per face, three panels: the true pose's axes, the prediction on the clean face and on the occluded
    one (worst occluded errors first, as given); two faces a row."""
    images, titles = [], []
    for p in pairs[:n]:
        t = p["true"]
        images += [
            with_axes(p["image_clean"], t),
            with_axes(p["image_clean"], p["pred_clean"]),
            with_axes(p["image_occ"], p["pred_occ"]),
        ]
        titles += [
            f"true: y{t[0]:+.0f} p{t[1]:+.0f} r{t[2]:+.0f}",
            f"clean: err {p['err_clean']:.1f}°",
            f"occluded {100 * p['occluded_fraction']:.0f}%: err {p['err_occ']:.1f}°",
        ]
    return image_grid(images, titles, ncols=6, size=2.0)


def reliability_curve(
    tables: dict[str, Sequence[dict]],
    ax=None,
    title: str = "Error versus uncertainty",
    uncertainty_label: str = "predicted std (deg)",
    path=None,
):
    """Mean absolute error per uncertainty bin (equal-count: terciles, deciles, ...), one line per model
    (:func:`hpe_jax.evaluation.uncertainty.reliability_table`).

    x is each bin's mean uncertainty; a calibrated model's line rises. With ``path`` the figure is also
    written as ``path`` with the suffixes ``.png`` and ``.pdf``.
    """
    fig, ax = _axes(ax, (5, 3.2))
    for name, rows in tables.items():
        ax.plot([r["uncertainty_mean"] for r in rows], [r["error_mean"] for r in rows], marker="o", label=name)
    n_bins = {len(rows) for rows in tables.values()}
    word = BIN_WORDS.get(n_bins.pop(), "bin") if len(n_bins) == 1 else "bin"
    ax.set_xlabel(f"{uncertainty_label}, {word} mean")
    ax.set_ylabel("mean absolute error (deg)")
    ax.set_title(title)
    return _finish(fig, ax, path)


def _finish(fig, ax, path, legend: bool = True):
    """Legend and layout; with ``path``, also saved as ``path`` with the suffixes ``.png`` and ``.pdf`` (the
    saved box fits the title, labels and a legend outside the axes: nothing is clipped)."""
    if legend:
        _legend_beside(ax)
    fig.tight_layout()
    if path is not None:
        for suffix in (".png", ".pdf"):
            out = Path(path).with_suffix(suffix)
            out.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(out, dpi=120, bbox_inches="tight")
    return fig


def robustness_curve(
    lines: dict[str, Sequence[tuple[float, float]]],
    points: dict[str, tuple[float, float]] | None = None,
    ax=None,
    title: str = "Robustness to occlusion",
    ylabel: str = "mean MAE (deg)",
    points_label: str = "mixed occluders",
    path=None,
    apart: Sequence[str] = (),
):
    """Error against the % of face covered, one line per model (:func:`hpe_jax.harness.robustness_tables.curve_lines`).

    ``lines``: per model the (coverage %, error) points of the clean set and the spoon levels, joined;
    ``points``: per model one unjoined point (the mixed-occluder set) as a hollow marker of the same colour.
    ``apart``: models drawn in a second panel with its own scale
    (:func:`hpe_jax.harness.robustness_tables.outliers`), so they do not flatten the others.
    With ``path`` the figure is also written as ``path`` with the suffixes ``.png`` and ``.pdf``.
    """
    apart = [m for m in apart if m in lines]
    if apart and ax is None:
        fig, (ax, ax2) = _plt().subplots(1, 2, figsize=(8.5, 3.6), gridspec_kw={"width_ratios": (3, 2)})
    else:
        fig, ax = _axes(ax, (5.5, 3.6))
        ax2, apart = None, []
    colours = dict(zip(lines, _plt().rcParams["axes.prop_cycle"].by_key()["color"] * len(lines)))
    for panel, names in ((ax, [m for m in lines if m not in apart]), (ax2, apart)):
        if panel is None:
            continue
        for name in names:
            xy = sorted(lines[name])
            panel.plot([p[0] for p in xy], [p[1] for p in xy], marker="o", label=name, color=colours[name])
            if points and name in points:
                panel.plot(
                    *points[name],
                    marker="D",
                    markersize=7,
                    markerfacecolor="none",
                    color=colours[name],
                    linestyle="none",
                )
        panel.set_xlabel("face pixels covered (%)")
    if points:
        ax.plot([], [], marker="D", markerfacecolor="none", color="k", linestyle="none", label=points_label)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    if ax2 is not None:
        ax2.set_title("apart: on the left's scale it would flatten the others", fontsize=8)
        _legend_beside(ax2)
        below = ax.legend(fontsize=LEGEND_FONT, loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=2)  # not on ax2
        fig.set_size_inches(fig.get_figwidth(), fig.get_figheight() + below.get_window_extent().height / fig.dpi)
    else:
        _legend_beside(ax)
    return _finish(fig, ax, path, legend=False)
