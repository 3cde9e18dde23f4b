"""Shared benchmark plumbing: machine facts, timing with warm-up and ``block_until_ready``, output.

Every benchmark prints a human table and one JSON document ``{"benchmark", "machine", "rows"}``; each
row carries the settings that make its figure comparable (backend, depth, resolution, batch, dtype,
conv path, threads). ``--json PATH`` also writes the document to a file.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from hpe_jax.core.machine import cpu_model, usable_cores, vector_extensions

LOAD_AT_START = os.getloadavg()[0]  # the 1-minute load average when the benchmark's process started


def machine_info() -> dict:
    """What a figure depends on besides its own settings, and when it was taken: the date (UTC) and the
    1-minute load average at the benchmark's start and now (other jobs on the machine skew figures)."""
    import jax  # here, not at the top: the PyTorch side of train_step imports this module without jax

    info = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="minutes"),
        "load_start": round(LOAD_AT_START, 2),
        "load_end": round(os.getloadavg()[0], 2),
        "cpu": cpu_model(),
        "vector_extensions": vector_extensions(),
        "cores": usable_cores(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": [d.device_kind for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        # glibc's malloc settings move the CPU step by ~10% (docs/performance.md): record them too.
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
    }
    try:
        import torch  # optional (the torch extra)

        info["torch"] = torch.__version__
    except ImportError:
        info["torch"] = None
    return info


def block(tree):
    """Wait for every array in ``tree`` (JAX dispatch is asynchronous)."""
    import jax  # lazy, as in machine_info

    return jax.block_until_ready(tree)


def bench_config(depth: int, size: int, batch: int, **fields):
    """The config a speed benchmark times: the default preset at a constant learning rate (the step has no
    schedule to compute), with this model depth, input size and batch, plus ``fields`` (dtype, conv_path,
    threads)."""
    from hpe_jax.training.configs import get_config

    return get_config("default", lr_schedule="constant", depth=depth, image_size=size, batch_size=batch, **fields)


def time_windows(
    run_window: Callable[[], None], *, warmup: Callable[[], None] | None = None, windows: int = 3
) -> list[float]:
    """Seconds taken by each of ``windows`` calls of ``run_window`` after one ``warmup`` call.

    ``run_window`` must block on its own results (``block``) before returning, and only at its end:
    one host sync per window, none per step, as in a real training loop.
    """
    if warmup is not None:
        warmup()
    out = []
    for _ in range(windows):
        t = time.perf_counter()
        run_window()
        out.append(time.perf_counter() - t)
    return out


def rate(items_per_window: int, seconds: Sequence[float]) -> dict:
    """Median and best items/s over timed windows (the median is the figure; best shows the noise)."""
    per_s = [items_per_window / s for s in seconds]
    return {
        "per_s": round(statistics.median(per_s), 2),
        "best_per_s": round(max(per_s), 2),
        "windows": len(per_s),
        "items_per_window": items_per_window,
    }


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, MiB (``ru_maxrss`` is KiB on Linux)."""
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(kib / (1024.0 if sys.platform != "darwin" else 1024.0 * 1024.0), 1)


def format_table(rows: Sequence[dict], columns: Sequence[str]) -> str:
    """A fixed-width text table of ``columns`` (missing values print as '-')."""
    cells = [[str(r.get(c, "-")) for c in columns] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


def report(
    name: str, rows: list[dict], columns: Sequence[str], json_path: str | None = None, extra: dict | None = None
) -> dict:
    """Print the table and the JSON document (and write it to ``json_path``); returns the document."""
    doc = {"benchmark": name, "machine": machine_info(), "rows": rows, **(extra or {})}
    print(
        f"\n== {name} ({doc['machine']['cpu']}, {doc['machine']['cores']} cores, "
        f"jax {doc['machine']['jax_backend']}) =="
    )
    print(format_table(rows, columns))
    text = json.dumps(doc, sort_keys=True)
    print(text, flush=True)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return doc


def parse_int_list(text: str) -> list[int]:
    """``"18,50"`` -> ``[18, 50]`` (argparse ``type=``)."""
    try:
        return [int(v) for v in text.split(",") if v]
    except ValueError:
        raise ValueError(f"expected comma-separated integers, got {text!r}") from None


def parse_str_list(text: str) -> list[str]:
    return [v for v in text.split(",") if v]
