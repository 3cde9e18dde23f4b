"""A run's log: ``metrics.jsonl`` always and, opt-in (``Config.tensorboard``), TensorBoard event files
holding the same scalars, for watching a run with ``tensorboard --logdir <workdir>``.

TensorBoard files are written with tensorboardX (the ``tensorboard`` extra): it needs no TensorFlow,
whereas ``clu.metric_writers``' summary writer and ``tf.summary`` do. Rows map to scalar tags:

* a training window ``{"step", "epoch", "loss", <its parts>, "lr", "images_per_s"}`` -> ``train/<key>``;
* an evaluation ``{"step", "eval": {set: metrics}}`` (or the final ``{"step", "eval_set", ...}``) ->
  ``eval/<builder>/<config>_<split>/<metric>`` for the numeric metrics (MAE per angle, mean, geodesic).

On resume both logs drop what was written after the restored step: the JSON lines are rewritten, and
TensorBoard is told to purge events from that step on (``purge_step``), so a kill never leaves
duplicate or torn entries.
"""

from __future__ import annotations

import json
import numbers
import os
from pathlib import Path

LOG_NAME = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"


def read_jsonl(path: Path) -> list[dict]:
    """The rows of a training log. A torn last line (the process died mid-write) is dropped; any
    other damage is a ``ValueError`` naming the file and line."""
    lines = Path(path).read_bytes().decode("utf-8", errors="replace").splitlines()
    rows = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if n == len(lines):
                break
            raise ValueError(f"{path}:{n}: damaged line in the training log ({e}); fix or delete the line") from None
    return rows


def truncate_log(path: Path, step: int) -> None:
    """Drop the lines written after ``step`` (the restored checkpoint's; 0 when there is none): they will
    be written again, so a kill never leaves duplicate or torn lines."""
    path = Path(path)
    if not path.exists():
        return
    keep = [r for r in read_jsonl(path) if r.get("step", 0) <= step]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in keep))
    os.replace(tmp, path)


def _tensorboard_writer(directory: Path, purge_step: int):
    try:
        from tensorboardX import SummaryWriter  # optional: only runs that ask for TensorBoard need it
    except ImportError:
        raise ValueError("tensorboard=true needs tensorboardX: pip install 'hpe_jax[tensorboard]'") from None
    return SummaryWriter(str(directory), purge_step=purge_step, flush_secs=10)


def scalars(row: dict) -> dict[str, float]:
    """The TensorBoard tags and values of one log row (see the module docstring)."""

    def numeric(d):
        return {k: float(v) for k, v in d.items() if isinstance(v, numbers.Real) and not isinstance(v, bool)}

    if "eval" in row:
        return {f"eval/{_tag(s)}/{k}": v for s, m in row["eval"].items() for k, v in numeric(m).items()}
    if "eval_set" in row:
        return {f"eval/{_tag(row['eval_set'])}/{k}": v for k, v in numeric(row).items() if k != "step"}
    return {f"train/{k}": v for k, v in numeric(row).items() if k not in ("step", "epoch")}


def _tag(set_name: str) -> str:
    """A set's name as TensorBoard keeps it (it turns ``:`` into ``_``): ``b/c:test`` -> ``b/c_test``."""
    return set_name.replace(":", "_")


class MetricsLog:
    """Appends rows to ``<workdir>/metrics.jsonl`` (and, with ``tensorboard``, their scalars to
    ``<workdir>/tensorboard/``), after truncating both to ``resume_step``."""

    def __init__(self, workdir, *, resume_step: int = 0, tensorboard: bool = False):
        self.path = Path(workdir) / LOG_NAME
        truncate_log(self.path, resume_step)
        self._written: set[tuple[int, str]] = set()
        self._tb = _tensorboard_writer(Path(workdir) / TENSORBOARD_DIR, resume_step + 1) if tensorboard else None

    def append(self, row: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(row, sort_keys=True) + "\n")
        if self._tb is None:
            return
        for tag, value in scalars(row).items():
            if (row["step"], tag) not in self._written:  # the final evaluation repeats the last epoch's
                self._tb.add_scalar(tag, value, row["step"])
                self._written.add((row["step"], tag))

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
