"""Several jobs on one work directory, as real processes: locks, the README's cluster recipe run as two
concurrent jobs, two full sweeps at once, two builds of one dataset at once."""

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hpe_jax.core.locks import FileLock, locked

pytestmark = pytest.mark.slow  # the fast tier (pytest -m "not slow") leaves these out

REPO = Path(__file__).resolve().parent.parent
FAST = ["--set", "max_steps=2", "max_eval_examples=16"]


def test_a_waiting_job_names_the_holder_and_a_killed_holder_frees_the_lock(tmp_path):
    lock = tmp_path / ".stage.lock"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from hpe_jax.core.locks import FileLock; "
            f"assert FileLock({str(lock)!r}, 'test').try_acquire(); print('held', flush=True); time.sleep(600)",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "held"
    assert not FileLock(lock, "me").try_acquire()
    lines = []
    try:

        def out(msg):
            lines.append(msg)
            holder.send_signal(signal.SIGKILL)  # flock is released by the kernel when its holder dies

        with locked(lock, "the stage", out=out):
            assert lines and f"pid {holder.pid}" in lines[0] and "waiting for the stage" in lines[0]
    finally:
        holder.kill()
        holder.wait()


def _env(root):
    return {
        **os.environ,
        "HPE_DATA_DIR": str(root / "tfds"),
        "HPE_WORKDIR": str(root / "work"),
        "PYTHONUNBUFFERED": "1",
    }


def _start(module, workdir, env, *extra):
    cmd = [
        sys.executable,
        "-m",
        f"experiments.{module}",
        "--preset",
        "smoke",
        "--workdir",
        str(workdir),
        "--no-progress",
        *extra,
    ]
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(*procs, timeout=900):
    outs = [p.communicate(timeout=timeout) for p in procs]
    for p, (_o, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]
    return "\n".join(o + e for o, e in outs)


def _computed(text, name):
    """How many times stage ``name`` was trained (its summary line says seconds, not [cached])."""
    return len(re.findall(rf"^\[\d+ s\] {re.escape(name)}:", text, re.M))


def _table_rows(md: Path):
    return [l.split("|")[1].strip() for l in md.read_text().splitlines() if l.startswith("| ") and "Method" not in l]


@pytest.fixture(scope="module")
def root(module_tmp):
    return module_tmp


def test_readme_cluster_recipe_as_two_concurrent_jobs(root):
    """Two --only jobs started together on a fresh workdir and data dir: the datasets and the teacher
    are built once (the other job waits), both cells finish, the last job's table has every row."""
    e = _env(root)
    orphan = root / "tfds" / "synthetic_heads" / "clean_smoke" / "incomplete.KILLED_1.0.0"
    orphan.mkdir(parents=True)
    text = _finish(
        _start("beta_sweep", root / "w", e, "--only", "beta_0", *FAST),
        _start("beta_sweep", root / "w", e, "--only", "beta_1", *FAST),
    )
    assert _computed(text, "teacher") == 1 and _computed(text, "beta_0") == 1 and _computed(text, "beta_1") == 1, text
    for config in ("clean_smoke", "occluded_smoke"):
        assert text.count(f"built synthetic_heads/{config} in ") == 1, text
    assert not orphan.exists()
    assert "waiting for" in text  # the second job said whose stage it waited for
    md = root / "w" / "beta_sweep" / "tables" / "beta_sweep_synthetic_heads.md"
    assert _table_rows(md) == ["Teacher (trained here on clean faces)", "β = 0", "β = 1"]


def test_two_full_sweeps_at_once_compute_every_stage_once(root):
    e = _env(root)  # datasets built by the test above (or now, once)
    text = _finish(_start("beta_sweep", root / "full", e, *FAST), _start("beta_sweep", root / "full", e, *FAST))
    names = ["teacher", "beta_0", "beta_0.5", "beta_0.99", "beta_0.999", "beta_1"]
    assert [_computed(text, n) for n in names] == [1] * len(names), text
    md = root / "full" / "beta_sweep" / "tables" / "beta_sweep_synthetic_heads.md"
    assert _table_rows(md) == [
        "Teacher (trained here on clean faces)",
        "β = 0",
        "β = 0.5",
        "β = 0.99",
        "β = 0.999",
        "β = 1",
    ]
