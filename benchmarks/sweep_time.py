"""A default sweep from nothing (fresh data dir and work dir: data build, pretraining, cells, compiles),
timed, with PyTorch's ResNet-18 / 64 px train step measured before, between and after its runs: the
yardstick that scales the wall time to the slow machine the 10-minute budget is stated for (58 img/s there).

    python -m benchmarks.sweep_time [--sweeps beta_sweep,alpha_sweep] [--repeats 2] [--samples 3] [--json PATH]

Each sweep runs ``--repeats`` times as ``python -m experiments.<sweep>`` in a child process (``/usr/bin/time``-like
figures from ``os.wait4``: wall, user and system CPU, peak RSS); the yardstick is measured ``--samples`` times
before the first run, between runs and after the last. A row: the sweep, its median wall (and range), CPU
seconds, peak RSS, the yardstick's median and range (img/s) and the wall scaled by the median over 58 img/s,
with the range the yardstick's own spread gives it: a machine's load moves the yardstick by +-25%.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import parse_str_list, report
from hpe_jax.cli import positive_int

SLOW_MACHINE_IMG_S = 58.0  # PyTorch ResNet-18 / 64 px, batch 32, on the machine the budget is stated for
REPO = Path(__file__).resolve().parent.parent
SETTINGS = ("sweep", "preset")  # what a row measured; FIGURES what it reports (also docs/performance.md's layout)
FIGURES = (
    "runs",
    "wall_s",
    "wall_range_s",
    "user_s",
    "sys_s",
    "peak_rss_gb",
    "torch_median",
    "torch_range",
    "scaled_min",
    "scaled_range_min",
)
COLUMNS = SETTINGS + FIGURES


def yardstick() -> float:
    """PyTorch's ResNet-18 / 64 px train step, img/s, as the budget's issue measured it (one process)."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.train_step",
            "--pairs",
            "18x64",
            "--steps",
            "5",
            "--windows",
            "3",
            "--isolation",
            "none",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    doc = json.loads([line for line in out.stdout.splitlines() if line.startswith("{")][-1])
    return next(r["images_per_s"] for r in doc["rows"] if r["backend"] == "torch-cpu")


def timed(cmd: list[str], env: dict) -> dict:
    """Run ``cmd``; its wall time, CPU times and peak RSS (``wait4``), and its exit status."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    return {
        "wall_s": round(wall, 1),
        "user_s": round(usage.ru_utime, 1),
        "sys_s": round(usage.ru_stime, 1),
        "peak_rss_gb": round(usage.ru_maxrss / 1024**2, 2),
        "status": os.waitstatus_to_exitcode(status),
        "stderr_tail": err[-2000:],
    }


def span(values, digits: int = 1) -> str:
    """``"low-high"`` of ``values``, rounded."""
    return f"{round(min(values), digits)}-{round(max(values), digits)}"


def sweep_row(sweep: str, preset: str, runs: list[dict], samples: list[float]) -> dict:
    """The row of one sweep's runs and the yardstick samples around them (see the module docstring)."""
    wall = statistics.median(r["wall_s"] for r in runs)
    torch = statistics.median(samples)
    scale = lambda img_s: wall * img_s / SLOW_MACHINE_IMG_S / 60  # noqa: E731
    return {
        "sweep": sweep,
        "preset": preset,
        "runs": len(runs),
        "wall_s": round(wall, 1),
        "wall_range_s": span([r["wall_s"] for r in runs]),
        **{k: round(statistics.median(r[k] for r in runs), 2) for k in ("user_s", "sys_s", "peak_rss_gb")},
        "torch_median": round(torch, 1),
        "torch_range": span(samples),
        "torch_samples": [round(x, 1) for x in samples],
        "scaled_min": round(scale(torch), 1),
        "scaled_range_min": span([scale(min(samples)), scale(max(samples))]),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.sweep_time", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--sweeps",
        type=parse_str_list,
        default=["beta_sweep", "alpha_sweep"],
        help="comma-separated experiments modules to time (default beta_sweep,alpha_sweep)",
    )
    p.add_argument("--preset", default="default", help="the preset each sweep runs (default: default)")
    p.add_argument("--repeats", type=positive_int, default=1, help="runs of each sweep, each from nothing (default 1)")
    p.add_argument(
        "--samples",
        type=positive_int,
        default=3,
        help="yardstick measurements before, between and after the runs (default 3)",
    )
    p.add_argument("--json", default=None, metavar="FILE", help="also write the rows and their machine to FILE")
    p.add_argument(
        "--keep",
        default=None,
        metavar="DIR",
        help="run in DIR/<sweep>/ (data dir and work dir) and keep it, instead of a temporary directory",
    )
    args = p.parse_args(argv)
    if importlib.util.find_spec("torch") is None:  # the yardstick is PyTorch's train step
        print('error: the yardstick needs PyTorch: pip install -e ".[torch]" (CPU wheel: README)', file=sys.stderr)
        return 2
    rows = []
    for sweep in args.sweeps:
        if args.keep and (Path(args.keep) / sweep).exists():
            print(f"error: {Path(args.keep) / sweep} exists: a timed sweep starts from nothing", file=sys.stderr)
            return 2
        samples = [yardstick() for _ in range(args.samples)]
        runs = []
        for i in range(args.repeats):
            with tempfile.TemporaryDirectory(prefix=f"sweep_time_{sweep}_") as tmp:
                root = Path(args.keep) / sweep / f"run_{i}" if args.keep else Path(tmp)
                env = {**os.environ, "HPE_DATA_DIR": f"{root}/tfds", "HPE_WORKDIR": f"{root}/work"}
                cmd = [sys.executable, "-m", f"experiments.{sweep}", "--preset", args.preset, "--no-progress"]
                runs.append(timed(cmd, env))
            if runs[-1]["status"] != 0:
                print(runs[-1]["stderr_tail"], file=sys.stderr)
                print(f"error: experiments.{sweep} exited with status {runs[-1]['status']}", file=sys.stderr)
                return 2
            samples += [yardstick() for _ in range(args.samples)]
        rows.append(sweep_row(sweep, args.preset, runs, samples))
    report("sweep_time", rows, COLUMNS, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
