"""Model exports run over datasets, for the notebooks: latents and their maps (t-SNE, neighbourhoods, kNN
yaw error), occlusion-severity examples, worst-first predictions and the bins' uncertainty (is it
informative, does it rise with occlusion?). Sweep results themselves: :mod:`hpe_jax.evaluation.analysis`."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from sklearn.decomposition import PCA
from sklearn.manifold import TSNE
from sklearn.model_selection import KFold, cross_val_predict
from sklearn.neighbors import KNeighborsRegressor, NearestNeighbors
from threadpoolctl import threadpool_limits

from hpe_jax.builds.datasets import open_source
from hpe_jax.data.crop_spec import EVAL_MARGINS
from hpe_jax.data.crops import crop_resize, loosen_box
from hpe_jax.data.images import decode_image
from hpe_jax.data.pipeline import Loader, SubsetSource, as_str
from hpe_jax.data.refs import DatasetRef
from hpe_jax.evaluation import uncertainty as unc_lib
from hpe_jax.evaluation.analysis import (
    TEACHER_CELL,
    data_dir_of,
    eval_sets,
    load_sweep,
    mean_over_seeds,
    model_dir,
    read_plan,
    sweep_command,
)
from hpe_jax.evaluation.evaluate import forward_batches
from hpe_jax.evaluation.inference import ExportRunner  # also called from here by the notebooks
from hpe_jax.evaluation.metrics import MAE_KEYS, combined_average, in_range_mask, markdown_table  # noqa: F401  (markdown_table: the notebooks call it from here)
from hpe_jax.evaluation.results import read_result, severity_levels, teacher_label
from hpe_jax.evaluation.uncertainty import BinUncertainty

# The paper's Figs. 9-10 colour the t-SNE maps by yaw range (degrees); the last bin is closed at 90.
YAW_EDGES = (-90.0, -45.0, -15.0, 15.0, 45.0, 90.0)
OUT_OF_RANGE = -1


# ---------------------------------------------------------------------------------------------------
# Running a model export over a dataset: latents, predictions, crops.


@dataclasses.dataclass
class Latents:
    """A model's outputs on the first ``n`` examples of a set (source order)."""

    name: str  # e.g. "teacher on occluded"
    source: str
    latents: np.ndarray  # float32 [n, D]
    angles: np.ndarray  # true (yaw, pitch, roll) float32 [n, 3]
    predictions: np.ndarray  # predicted (yaw, pitch, roll) float32 [n, 3]
    ids: list[str]
    occluded_fraction: np.ndarray  # float32 [n]
    crops: np.ndarray | None = None  # the model's uint8 input crops [n, S, S, 3], when kept
    uncertainty: BinUncertainty | None = None  # the bin uncertainty of the predictions (hpe_jax.evaluation.uncertainty)

    @property
    def errors(self) -> np.ndarray:
        """Absolute error per angle [n, 3]."""
        return np.abs(self.predictions - self.angles)


def open_set(spec, data_dir=None):
    """A source from a set name (``builder/config:split``) or an already open source."""
    return open_source(spec, data_dir) if isinstance(spec, str) else spec


def compute_latents(
    export,
    source,
    n: int = 96,
    *,
    data_dir=None,
    name: str | None = None,
    batch_size: int = 32,
    keep_crops: bool = False,
) -> Latents:
    """Latents and predictions of a model export (path or :class:`ExportRunner`) on the first ``n``
    examples of ``source`` (a set name or a source), on the model's own evaluation crop."""
    runner = export if isinstance(export, ExportRunner) else ExportRunner(export)
    src = open_set(source, data_dir)
    sub = SubsetSource(src, n)
    # A fixed batch shape (the loader pads the last batch): one compilation per export.
    loader = Loader(sub, min(batch_size, max(len(sub), 1)), runner.crop, train=False, num_threads=2)
    lat, logits, pred, true, ids, crops = [], [], [], [], [], []
    for batch, (z, lg, a) in forward_batches(lambda b: runner.outputs(b["image"]), loader.epoch(0)):
        v = batch["valid"]
        lat.append(z[v])
        logits.append(lg[v])
        pred.append(a[v])
        true.append(batch["angles"][v])
        ids += list(batch["id"][v])
        if keep_crops:
            crops.append(batch["image"][v])
    frac = np.array([float(sub[i]["occluded_fraction"]) for i in range(len(sub))], np.float32)
    pred = np.concatenate(pred)
    return Latents(
        name or f"{runner.export_dir.parent.name} on {getattr(src, 'name', source)}",
        str(getattr(src, "name", source)),
        np.concatenate(lat),
        np.concatenate(true),
        pred,
        [str(i) for i in ids],
        frac,
        np.concatenate(crops) if keep_crops else None,
        runner.uncertainty(np.concatenate(logits), pred),
    )


def latent_study(
    teacher, student, occluded_set: str, clean_set: str, n: int = 96, *, data_dir=None
) -> dict[str, Latents]:
    """Teacher and student (exports or runners) on the first ``n`` clean and occluded twins:
    ``{"teacher, clean", "teacher, occluded", "student, clean", "student, occluded"}``."""
    sets = {"clean": open_source(clean_set, data_dir), "occluded": open_source(occluded_set, data_dir)}
    out = {}
    for who, export in (("teacher", teacher), ("student", student)):
        runner = export if isinstance(export, ExportRunner) else ExportRunner(export)
        for kind, src in sets.items():
            out[f"{who}, {kind}"] = compute_latents(runner, src, n, name=f"{who}, {kind}")
    aligned(out["teacher, clean"], out["teacher, occluded"])
    return out


# ---------------------------------------------------------------------------------------------------
# Latent-space maps and their numeric companions.


def tsne_2d(latents: np.ndarray, seed: int = 0, *, perplexity: float = 30.0, pca_dims: int = 50) -> np.ndarray:
    """2-D t-SNE map of ``latents`` [n, D] after PCA to at most ``pca_dims`` dimensions (the usual
    recipe: PCA removes noise directions and makes t-SNE's neighbour search cheap)."""
    x = np.asarray(latents, np.float64)
    n = len(x)
    if n < 5:
        raise ValueError(f"t-SNE needs at least 5 points, got {n}")
    dims = min(pca_dims, x.shape[1], n)
    x = PCA(n_components=dims, random_state=seed).fit_transform(x) if dims < x.shape[1] else x
    # t-SNE requires perplexity < n; scikit-learn's rule of thumb keeps it below n / 3.
    perp = min(perplexity, max(2.0, (n - 1) / 3.0))
    with single_threaded():
        return TSNE(n_components=2, perplexity=perp, init="pca", random_state=seed).fit_transform(x).astype(np.float32)


def single_threaded():
    """OpenMP / BLAS limited to one thread. After JAX has run in the process, XLA's worker threads and
    scikit-learn's OpenMP threads contend for the cores: measured on 2 cores, t-SNE of 96 points took
    5 s with the default threads and 0.4 s with one."""
    return threadpool_limits(limits=1)


def yaw_range_labels(yaw, edges: Sequence[float] = YAW_EDGES) -> np.ndarray:
    """Bin index of each yaw in ``[e0, e1), [e1, e2), ..., [e_{k-1}, e_k]``; ``OUT_OF_RANGE`` outside."""
    yaw = np.asarray(yaw, np.float64)
    edges = np.asarray(edges, np.float64)
    idx = np.searchsorted(edges, yaw, side="right") - 1
    idx = np.where(yaw == edges[-1], len(edges) - 2, idx)  # the last bin includes its right edge
    bad = ~np.isfinite(yaw) | (yaw < edges[0]) | (yaw > edges[-1])
    return np.where(bad, OUT_OF_RANGE, idx).astype(np.int64)


def yaw_range_names(edges: Sequence[float] = YAW_EDGES) -> list[str]:
    """Legend text of the yaw bins, e.g. ``[-90, -45)`` ... ``[45, 90]``."""
    e = [f"{v:g}" for v in edges]
    return [f"[{e[i]}, {e[i + 1]}{']' if i == len(e) - 2 else ')'}" for i in range(len(e) - 1)]


def knn_yaw_error(points: np.ndarray, yaw, *, k: int = 5, folds: int = 5, seed: int = 0) -> float:
    """Cross-validated MAE (degrees) of predicting yaw from ``points`` by k-nearest-neighbour regression:
    low when points of similar yaw lie together (how well a map keeps pose)."""
    points = np.asarray(points, np.float64)
    yaw = np.asarray(yaw, np.float64)
    if len(points) != len(yaw):
        raise ValueError(f"{len(points)} points but {len(yaw)} yaw values")
    folds = min(folds, len(points))
    k = min(k, len(points) - -(-len(points) // folds))  # each training fold must hold k points
    cv = KFold(n_splits=folds, shuffle=True, random_state=seed)
    with single_threaded():
        pred = cross_val_predict(KNeighborsRegressor(n_neighbors=k), points, yaw, cv=cv)
    return float(np.mean(np.abs(pred - yaw)))


def _neighbours(x: np.ndarray, k: int) -> np.ndarray:
    with single_threaded():
        idx = NearestNeighbors(n_neighbors=k + 1).fit(x).kneighbors(x, return_distance=False)
    # Drop each point itself (normally column 0; with duplicate points it may sit elsewhere).
    out = np.empty((len(x), k), np.int64)
    for i, row in enumerate(idx):
        row = row[row != i]
        out[i] = row[:k]
    return out


def neighbourhood_preservation(high: np.ndarray, low: np.ndarray, k: int = 10) -> float:
    """Mean fraction of each point's ``k`` nearest neighbours in ``high`` that are also among its ``k``
    nearest in ``low`` (1: the map keeps every neighbourhood; a random map gives about k / (n - 1))."""
    high = np.asarray(high, np.float64)
    low = np.asarray(low, np.float64)
    if len(high) != len(low):
        raise ValueError(f"{len(high)} points in the latent space but {len(low)} in the map")
    if not 0 < k < len(high):
        raise ValueError(f"k must be in [1, {len(high) - 1}], got {k}")
    a, b = _neighbours(high, k), _neighbours(low, k)
    return float(np.mean([len(set(ra) & set(rb)) / k for ra, rb in zip(a, b)]))


def mean_latent_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean Euclidean distance between paired rows of two latent arrays."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"latent arrays differ in shape: {a.shape} vs {b.shape}")
    return float(np.mean(np.linalg.norm(a - b, axis=1)))


def aligned(a: Latents, b: Latents) -> None:
    if a.ids != b.ids:
        raise ValueError(
            f"{a.name!r} and {b.name!r} hold different examples (ids differ); use twin sets in the same order"
        )


def latent_distances(student_occ: Latents, teacher_occ: Latents, teacher_clean: Latents) -> dict:
    """How far occlusion moves the latent from the teacher's clean latent (the LSR target).

    ``student_occ_vs_teacher_clean``: what LSR minimises; ``teacher_occ_vs_teacher_clean``: the same
    distance without LSR. ``teacher_clean_norm`` (mean norm of the target) puts both on a scale.
    """
    aligned(student_occ, teacher_clean)
    aligned(teacher_occ, teacher_clean)
    return {
        "student_occ_vs_teacher_clean": mean_latent_distance(student_occ.latents, teacher_clean.latents),
        "teacher_occ_vs_teacher_clean": mean_latent_distance(teacher_occ.latents, teacher_clean.latents),
        "teacher_clean_norm": float(np.mean(np.linalg.norm(teacher_clean.latents, axis=1))),
    }


def map_summary(lat: Latents, xy: np.ndarray, *, k: int = 10, seed: int = 0) -> dict:
    """Numeric companion of one t-SNE map: kNN yaw error from the map and from the latents, and
    neighbourhood preservation."""
    keep = in_range_mask(lat.angles)  # the evaluation protocol's filter (|angle| < 99)
    return {
        "map": lat.name,
        "n": len(xy),
        "knn_yaw_mae_map": knn_yaw_error(xy, lat.angles[:, 0], seed=seed),
        "knn_yaw_mae_latent": knn_yaw_error(lat.latents, lat.angles[:, 0], seed=seed),
        "neighbourhood_preservation": neighbourhood_preservation(lat.latents, xy, k=min(k, len(xy) - 1)),
        "pose_mae": float(lat.errors[keep].mean()) if keep.any() else None,
    }


# ---------------------------------------------------------------------------------------------------
# Occlusion severity.


def severity_sets(root) -> list[tuple[int, str]]:
    """``[(level, set name), ...]`` of a sweep's spoon-level evaluation sets, by level."""
    levels = severity_levels(eval_sets(root))
    if not levels:
        raise ValueError(f"{root}: no spoon_level_<k> evaluation set; run `{sweep_command('severity_sweep')}` first")
    return levels


def severity_examples(
    root, indices: Sequence[int] = (0, 1, 2), *, data_dir=None, size: int = 96, with_clean: bool = True
) -> list[dict]:
    """The same faces at every spoon level (level 0: the clean twin, when ``with_clean``):
    ``{"level", "set", "index", "id", "image" (display crop), "occluded_fraction"}``, level order then
    index order. Raises if the sets do not hold the same face at an index."""
    data_dir = data_dir or data_dir_of(root)
    levels = severity_sets(root)
    if with_clean:
        levels = [(0, str(DatasetRef.parse(levels[0][1]).clean_twin()))] + levels
    out = []
    ids: dict[int, str] = {}
    for level, spec in levels:
        src = open_set(spec, data_dir)
        for i in indices:
            rec = src[int(i)]
            if ids.setdefault(int(i), as_str(rec["id"])) != as_str(rec["id"]):
                raise ValueError(
                    f"{spec} example {i} is {as_str(rec['id'])!r}, not {ids[int(i)]!r} as in the other levels"
                )
            out.append(
                {
                    "level": level,
                    "set": spec,
                    "index": int(i),
                    "id": as_str(rec["id"]),
                    "image": display_crop(rec, size),
                    "occluded_fraction": float(rec["occluded_fraction"]),
                }
            )
    return out


def severity_mae(root) -> list[dict]:
    """MAE per spoon level and method (mean over seeds), with the level's mean face coverage in % when the
    sweep recorded it (``severity_levels.json``): ``{"method", "kind", "level", "set", "covered_pct", <angles>}``."""
    root = Path(root)
    levels = dict((spec, lvl) for lvl, spec in severity_sets(root))
    cover_file = root / "severity_levels.json"
    cover = json.loads(cover_file.read_text()) if cover_file.exists() else {}
    rows = [r for r in mean_over_seeds(load_sweep(root)) if r["set"] in levels]
    for r in rows:
        r["covered_pct"] = 100.0 * cover[r["set"]] if r["set"] in cover else None
    rows.sort(key=lambda r: (r["method"], r["level"]))
    return rows


def display_crop(rec: dict, size: int = 96, k: float = 0.2) -> np.ndarray:
    """The region of the evaluation crop (Hopenet's loosened box), at ``size`` pixels for display."""
    image = decode_image(rec["image"], f"example {rec.get('id')!r}")
    return crop_resize(image, loosen_box(rec["face_box"], k, EVAL_MARGINS), size)


# ---------------------------------------------------------------------------------------------------
# Predictions.


def worst_first(errors: np.ndarray) -> np.ndarray:
    """Indices ordered by mean absolute error over the three angles, largest first (ties: lower index)."""
    e = np.asarray(errors, np.float64).reshape(len(errors), -1).mean(axis=1)
    return np.argsort(-e, kind="stable")


def prediction_pairs(
    export, occluded_set: str, clean_set: str, n: int = 32, *, data_dir=None, size: int = 96
) -> list[dict]:
    """One model on the clean and the occluded twin of each of the first ``n`` faces, worst occluded
    error first: ``{"id", "true", "pred_clean", "pred_occ", "err_clean", "err_occ", "occluded_fraction",
    "image_clean", "image_occ"}`` (errors: mean absolute over the angles; images: display crops)."""
    runner = export if isinstance(export, ExportRunner) else ExportRunner(export)
    occ_src, clean_src = open_set(occluded_set, data_dir), open_set(clean_set, data_dir)
    occ = compute_latents(runner, occ_src, n, name="occluded")
    clean = compute_latents(runner, clean_src, n, name="clean")
    aligned(occ, clean)
    out = []
    for i in worst_first(occ.errors):
        i = int(i)
        out.append(
            {
                "id": occ.ids[i],
                "true": occ.angles[i],
                "pred_clean": clean.predictions[i],
                "pred_occ": occ.predictions[i],
                "err_clean": float(clean.errors[i].mean()),
                "err_occ": float(occ.errors[i].mean()),
                "occluded_fraction": float(occ.occluded_fraction[i]),
                "image_clean": display_crop(clean_src[i], size, runner.crop.eval_k),
                "image_occ": display_crop(occ_src[i], size, runner.crop.eval_k),
            }
        )
    return out


def format_angles(angles) -> str:
    yaw, pitch, roll = (float(a) for a in angles)
    return f"y{yaw:+.1f} p{pitch:+.1f} r{roll:+.1f}"


def prediction_rows(pairs: Sequence[dict]) -> list[dict]:
    """Table rows of :func:`prediction_pairs` output, angles as ``y.. p.. r..`` text, images left out."""
    return [
        {
            "id": p["id"],
            "true": format_angles(p["true"]),
            "pred_occ": format_angles(p["pred_occ"]),
            "pred_clean": format_angles(p["pred_clean"]),
            "err_occ": p["err_occ"],
            "err_clean": p["err_clean"],
            "occluded_fraction": p["occluded_fraction"],
        }
        for p in pairs
    ]


# ---------------------------------------------------------------------------------------------------
# Uncertainty from the bins (hpe_jax.evaluation.uncertainty): is it informative, and does it rise with occlusion?


def sweep_models(root) -> dict[str, Path]:
    """``{label: model export}`` of a sweep's teacher (trained here, the shared pretraining stage, or the
    imported export its row evaluated) and its finished cells (first seed)."""
    root = Path(root)
    out = {}
    rec_file = root / TEACHER_CELL / "metrics.json"
    if rec_file.is_file():
        try:
            out[teacher_label(read_result(rec_file))] = model_dir(root, TEACHER_CELL)
        except FileNotFoundError:  # a row whose export is gone (a moved import): the cells still answer
            pass
    for c in read_plan(root)["cells"]:
        d = root / c["dir"] / "model"
        if c["label"] not in out and (d / "model.json").is_file():
            out[c["label"]] = d
    if not out:
        raise FileNotFoundError(
            f"{root}: no finished model export: run `{sweep_command(root.name)} --workdir {root.parent}` first"
        )
    return out


def severity_uncertainty_sets(root) -> dict[str, str]:
    """``{"clean": clean twin, "L1": spoon level 1, ..., "L6": ...}`` of a sweep's spoon-level sets."""
    levels = severity_sets(root)
    return {"clean": str(DatasetRef.parse(levels[0][1]).clean_twin()), **{f"L{k}": spec for k, spec in levels}}


def _kept(unc: BinUncertainty, mask: np.ndarray) -> BinUncertainty:
    return BinUncertainty(angles=unc.angles[mask], std=unc.std[mask], entropy=unc.entropy[mask])


def uncertainty_study(
    export, sets, n: int = 96, *, data_dir=None, bins: int = 10, kind: unc_lib.Kind = "std", name: str | None = None
) -> dict:
    """One model export's bin uncertainty on the first ``n`` examples of each set (``{label: set name or
    source}``, or a sequence of set names labelled by themselves), labels outside [-99, 99) dropped:

    - ``"sets"``: one row per set ``{"model", "set", "count", "covered_pct", "mae", "std_mean",
      "entropy_mean", "rho", "pvalue", "rho_entropy"}`` (``rho``: Spearman of the three-angle mean
      ``kind`` against the mean absolute error; ``rho_entropy`` the same for the entropy);
    - ``"by_set"``: :func:`hpe_jax.evaluation.uncertainty.uncertainty_by_group` of ``kind`` per set label (mean and
      median; on spoon levels it should rise with occlusion);
    - ``"reliability"``: ``{"<model>, <label>": reliability table}``
      (:func:`hpe_jax.evaluation.plotting.reliability_curve`).
    """
    runner = export if isinstance(export, ExportRunner) else ExportRunner(export)
    name = name or runner.export_dir.parent.name
    named = dict(sets) if isinstance(sets, dict) else {str(s): s for s in sets}
    rows, scores, groups, tables = [], [], [], {}
    for label, spec in named.items():
        lat = compute_latents(runner, spec, n, data_dir=data_dir, name=f"{name}, {label}")
        keep = in_range_mask(lat.angles)
        if not keep.any():
            raise ValueError(f"{lat.source}: none of the first {n} examples has all labels in [-99, 99)")
        unc, true = _kept(lat.uncertainty, keep), lat.angles[keep]
        err = np.abs(unc.angles - true).mean(axis=1)
        rho = unc_lib.spearman(unc.score(kind), err)
        rows.append(
            {
                "model": name,
                "set": label,
                "count": int(keep.sum()),
                "covered_pct": 100.0 * float(lat.occluded_fraction[keep].mean()),
                "mae": float(err.mean()),
                "std_mean": float(unc.std.mean()),
                "entropy_mean": float(unc.entropy.mean()),
                "rho": rho["rho"],
                "pvalue": rho["pvalue"],
                "rho_entropy": unc_lib.spearman(unc.score("entropy"), err)["rho"],
            }
        )
        tables[f"{name}, {label}"] = unc_lib.reliability_table(unc.score(kind), err, bins)
        scores.append(unc.score(kind))
        groups += [label] * int(keep.sum())
    by_set = unc_lib.uncertainty_by_group(np.concatenate(scores), np.array(groups))
    order = {label: i for i, label in enumerate(named)}
    return {
        "model": name,
        "kind": kind,
        "sets": rows,
        "reliability": tables,
        "by_set": sorted(by_set, key=lambda r: order[r["group"]]),
    }
