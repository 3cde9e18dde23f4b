"""Sweeps launched as jobs through submitit's local executor (real subprocesses, the code path of
``--launcher slurm``): the same tables as the in-process run, and a killed cell job resubmitted by
rerunning the command."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # the fast tier (pytest -m "not slow") leaves these out

pytest.importorskip("submitit")

REPO = Path(__file__).resolve().parent.parent
CELLS = ["beta_0", "beta_1"]
FAST = ["--set", "max_steps=6", "max_eval_examples=16", "log_every_steps=1", "checkpoint_every_steps=1000"]


def sweep_cmd(workdir, *extra):
    return [
        sys.executable,
        "-m",
        "experiments.beta_sweep",
        "--preset",
        "smoke",
        "--workdir",
        str(workdir),
        "--no-progress",
        "--only",
        *CELLS,
        *FAST,
        *extra,
    ]


def table(workdir) -> str:
    return (Path(workdir) / "beta_sweep" / "tables" / "beta_sweep_synthetic_heads.md").read_text()


def descendants(pid: int) -> list[int]:
    """``pid`` and every process below it (from /proc), so a job and its task die together."""
    children = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p, [])
    return out


@pytest.fixture(scope="module")
def env(module_tmp):
    return module_tmp, {
        **os.environ,
        "HPE_DATA_DIR": str(module_tmp / "tfds"),
        "HPE_WORKDIR": str(module_tmp / "w"),
        "PYTHONUNBUFFERED": "1",
    }


@pytest.mark.slow
def test_a_local_launch_gives_the_in_process_table_and_a_killed_job_resumes_on_rerun(env):
    root, e = env
    ref = subprocess.run(sweep_cmd(root / "ref"), cwd=REPO, env=e, capture_output=True, text=True, timeout=900)
    assert ref.returncode == 0, ref.stderr[-3000:]

    launched = subprocess.run(
        sweep_cmd(root / "jobs", "--launcher", "local"), cwd=REPO, env=e, capture_output=True, text=True, timeout=1800
    )
    assert launched.returncode == 0, launched.stdout[-2000:] + launched.stderr[-3000:]
    assert "[launch] shared stages: job" in launched.stdout and "[launch] 2 cell jobs" in launched.stdout
    assert table(root / "jobs") == table(root / "ref") and table(root / "ref") in launched.stdout

    # Kill the first cell's job mid-training (SIGKILL, no checkpoint after its start), then rerun.
    p = subprocess.Popen(
        sweep_cmd(root / "killed", "--launcher", "local"),
        cwd=REPO,
        env=e,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    job = None
    for line in p.stdout:
        if line.startswith("[launch] 2 cell jobs: "):
            job = int(line.split(": ")[1].split(",")[0])
            break
    log = root / "killed" / "beta_sweep" / CELLS[0] / "seed_0" / "metrics.jsonl"
    deadline = time.time() + 600
    while time.time() < deadline and not (log.exists() and log.read_text().count("\n") >= 2):
        time.sleep(0.2)
    for pid in descendants(job):
        os.kill(pid, signal.SIGKILL)
    p.communicate(timeout=900)
    assert p.returncode != 0 and not (log.parent / "metrics.json").exists()
    again = subprocess.run(
        sweep_cmd(root / "killed", "--launcher", "local"), cwd=REPO, env=e, capture_output=True, text=True, timeout=1800
    )
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-3000:]
    assert table(root / "killed") == table(root / "ref")
    other = json.loads((root / "killed" / "beta_sweep" / CELLS[1] / "seed_0" / "metrics.json").read_text())
    assert other["train_steps"] == 6  # the other cell finished in the first launch and was only cached


def test_a_failed_job_is_named_by_its_cell_and_its_first_error_line(tmp_path):
    """Issue 38: "[launch] job 4898 failed: - …log.out", with no cell name and no cause."""
    import types

    from experiments import launch

    class Job:
        def __init__(self, job_id, log, error=None):
            self.job_id, self.paths, self.error = job_id, types.SimpleNamespace(stderr=log), error

        def result(self):
            if self.error:
                raise self.error

    log = tmp_path / "4898_0_log.err"
    log.write_text("built synthetic_heads/clean\nerror: synthetic_heads/occluded: not built\nTraceback ...\nlast\n")
    jobs = [Job("4897", tmp_path / "none.err"), Job("4898", log, RuntimeError("submitit:\n-"))]
    said = []
    assert launch.wait_jobs(jobs, ["cell beta_0 seed 0", "cell beta_0.5 seed 1"], said.append) == 1
    assert said == [
        f"[launch] cell beta_0.5 seed 1 (job 4898) failed: error: synthetic_heads/occluded: not built (log: {log})"
    ]
    assert launch.cell_args([("beta_0", 2)]) == [
        ["--only", "beta_0", "--seed", "2", "--seeds", "1", "--stages", "cells"]
    ]
