"""The whole CPU benchmark suite at small sizes, one command (< 10 min on a 2-core machine).

    python -m benchmarks.run_all [--out-dir workdir/benchmarks] [--data-dir DIR] [--quick]

Runs, in order: train_step (JAX vs PyTorch: ResNet-18 64 px and ResNet-50 224 px, batch 32),
end_to_end, input_pipeline, evaluate, occlusion, teacher_lookup, teacher_modes; prints every table and writes one
JSON per benchmark plus ``suite.json`` (all documents) into ``--out-dir``. ``--quick`` shrinks
everything further (a smoke run of about a minute). The synthetic ``clean`` dataset is built into
the data dir on first use (~17 s).
"""

from __future__ import annotations

import argparse
import importlib
import json
import time
import traceback
from pathlib import Path

from hpe_jax.core.paths import default_workdir


def suite(data_dir: str | None, quick: bool) -> list[tuple[str, list[str]]]:
    dd = ["--data-dir", data_dir] if data_dir else []
    if quick:
        return [
            ("train_step", ["--pairs", "18x64", "--batches", "8", "--steps", "1", "--windows", "1"]),
            ("end_to_end", ["--batch", "8", "--steps", "2", *dd]),
            ("input_pipeline", ["--sizes", "64", "--threads", "1", "--batches", "2", "--batch", "8", *dd]),
            ("evaluate", ["--batch", "8", "--batches", "2", *dd]),
            ("occlusion", ["--sizes", "96", "--n", "20"]),
            ("teacher_lookup", ["--lookups", "20", "--batch", "8", "--steps", "1"]),
            ("teacher_modes", ["--size", "32", "--batch", "8", "--steps", "1", "--windows", "1"]),
        ]
    return [
        ("train_step", ["--pairs", "18x64,50x224", "--batches", "32", "--steps", "2", "--windows", "2"]),
        ("end_to_end", ["--depth", "18", "--size", "64", "--batch", "32", "--steps", "10", *dd]),
        ("input_pipeline", ["--sizes", "64,224", "--threads", "1,0", "--batches", "10", *dd]),
        ("evaluate", ["--batch", "64", "--batches", "4", *dd]),
        ("occlusion", ["--sizes", "96,256", "--n", "100"]),
        ("teacher_lookup", ["--count", "3000", "--dim", "512", "--batch", "32", "--lookups", "200"]),
        ("teacher_modes", ["--depth", "18", "--size", "48", "--batch", "32", "--steps", "4", "--windows", "2"]),
    ]


def run_one(name: str, argv: list[str], out_dir: Path) -> dict:
    mod = importlib.import_module(f"benchmarks.{name}")
    path = out_dir / f"{name}.json"
    t = time.perf_counter()
    try:
        mod.main([*argv, "--json", str(path)])
        doc = json.loads(path.read_text())
    except Exception as e:  # one failing benchmark must not hide the others' figures
        traceback.print_exc()
        doc = {"benchmark": name, "error": f"{type(e).__name__}: {e}"}
    doc["wall_s"] = round(time.perf_counter() - t, 1)
    return doc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.run_all", description=__doc__.splitlines()[0])
    p.add_argument("--out-dir", default=str(default_workdir() / "benchmarks"))
    p.add_argument("--data-dir", default=None)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--only", default=None, help="comma-separated subset of benchmark names")
    args = p.parse_args(argv)
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    only = set(args.only.split(",")) if args.only else None
    docs = [run_one(name, a, out_dir) for name, a in suite(args.data_dir, args.quick) if only is None or name in only]
    (out_dir / "suite.json").write_text(json.dumps(docs, indent=1, sort_keys=True) + "\n")
    print("\n== suite ==")
    for d in docs:
        print(f"{d['benchmark']:<15} {'ERROR ' + d['error'] if 'error' in d else 'ok'}  ({d['wall_s']} s)")
    print(f"results in {out_dir}")
    return 1 if any("error" in d for d in docs) else 0


if __name__ == "__main__":
    raise SystemExit(main())
