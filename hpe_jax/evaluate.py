"""``python -m hpe_jax.evaluate`` / ``hpe-evaluate``: MAE of a model export on datasets
(:mod:`hpe_jax.evaluation.evaluate`). The arguments are parsed before the library and JAX load, so ``--help``
answers at once.

    python -m hpe_jax.evaluate --checkpoint EXPORT --dataset aflw2000_3d/clean:test [--dataset-dir DIR]
"""

from __future__ import annotations

import argparse
import itertools
import sys

from hpe_jax.cli import add_occluder_argument, error, positive_int
from hpe_jax.core.names import ERRORS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpe_jax.evaluate",
        description="MAE (yaw, pitch, roll, average, geodesic) of a model export on datasets",
    )
    p.add_argument("--checkpoint", required=True, help="model export directory (train/lsr output, or an import)")
    p.add_argument(
        "--dataset",
        action="append",
        default=[],
        metavar="SPEC",
        help="builder/config:split, e.g. aflw2000_3d/clean:test (repeatable; built on first use)",
    )
    p.add_argument(
        "--dataset-dir",
        action="append",
        default=[],
        metavar="DIR",
        help="a folder of AFLW2000-style imageNNNNN.jpg + .mat pairs, read as it is (repeatable; no build)",
    )
    p.add_argument("--data-dir", default=None, help="TFDS data dir (default $HPE_DATA_DIR or workdir/tfds)")
    add_occluder_argument(p)
    p.add_argument("--max-examples", type=int, default=None, help="cap per dataset")
    p.add_argument(
        "--batch-size", type=positive_int, default=64, help="images per forward (the figures do not depend on it)"
    )
    p.add_argument(
        "--error",
        choices=ERRORS,
        default="standard",
        help="how an angle's error counts: standard |pred - true| (every table), or sixdrepnet, 6DRepNet's test.py "
        "(the least of |d|, |d +- 360|, |d +- 180|), to reproduce its authors' row",
    )
    p.add_argument(
        "--json",
        metavar="FILE",
        default=None,
        help="also write the figures with what produced them (the export, versions, commit, CPU, XLA flags, native "
        "kernel, huge pages) to FILE",
    )
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    from hpe_jax.data.errors import DataError
    from hpe_jax.data.folders import iter_folder_records
    from hpe_jax.data.occluder_source import resolve_library
    from hpe_jax.evaluation import evaluate as ev
    from hpe_jax.evaluation.inference import ExportPredictor, export_label, note_if_synthetic_on_real
    from hpe_jax.evaluation.metrics import MAE_COLUMNS, MAE_HEADER, NonFiniteError, markdown_table
    from hpe_jax.nn import checkpoint as ckpt_lib

    label = args.checkpoint
    args.occluder_library = resolve_library(args.occluder_library)
    try:
        if not args.dataset and not args.dataset_dir:
            raise ValueError("give --dataset SPEC or --dataset-dir DIR (each repeatable)")
        specs = [ev.check_dataset(s) for s in args.dataset]  # names first: they cost nothing to check
        folders = [ev.check_folder(d) for d in args.dataset_dir]
        export = ev.check_export(args.checkpoint)
        meta = ckpt_lib.read_model_meta(export)
        label = export_label(export, meta)
        say = lambda msg: print(msg, file=sys.stderr)
        note_if_synthetic_on_real(label, meta, specs, real_images=bool(folders), say=say)
        metrics = ev.evaluate_export(
            export,
            specs,
            data_dir=args.data_dir,
            max_examples=args.max_examples,
            batch_size=args.batch_size,
            occluder_library=args.occluder_library,
            error=args.error,
        )
        predictor = ExportPredictor(export) if folders else None
        for d in folders:
            records = iter_folder_records(d)
            if args.max_examples:
                records = itertools.islice(records, args.max_examples)
            try:
                metrics[str(d)] = ev.score_records(predictor, records, batch_size=args.batch_size, error=args.error)
            except NonFiniteError as e:
                raise NonFiniteError(f"on {d}: {e}") from None
    except NonFiniteError as e:
        return error(f"{label}: {e}")
    except (ckpt_lib.CheckpointError, DataError, FileNotFoundError, ValueError) as e:
        return error(e)
    if args.json:
        write_result_file(args, label, export, metrics)
    rows = [{"model": label, "set": spec, **m} for spec, m in metrics.items()]
    print(markdown_table(rows, MAE_COLUMNS, digits=3, header=MAE_HEADER), end="")
    for spec, m in metrics.items():
        kept = f"kept {m['count']}, dropped {m['dropped']}"
        print(f"{spec}: {kept} (a label outside [-99, 99); predictions are not filtered)")
    if args.error == "sixdrepnet":
        print(
            "error: 6DRepNet's test.py (an angle's error is the least of |d|, |d +- 360|, |d +- 180|: a half-turn flip "
            "is forgiven); the standard |d| is every other table's (docs/harness.md, 6DRepNet)"
        )
    return 0


def write_result_file(args, label: str, export, metrics: dict) -> None:
    """``--json``: the figures and their provenance, written whole (atomically)."""
    import json

    from hpe_jax.core.fsutil import atomic_write
    from hpe_jax.core.provenance import git_commit, package_versions
    from hpe_jax.nn import checkpoint as ckpt_lib
    from hpe_jax.nn.runtime import runtime_record

    doc = {
        "model": label,
        "export": str(export),
        "fingerprint": ckpt_lib.fingerprint(export),
        "error": args.error,
        "occluder_library": args.occluder_library,
        "sets": metrics,
        "versions": package_versions(),
        "git_commit": git_commit(),
        "runtime": runtime_record(),
    }
    atomic_write(args.json, json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
