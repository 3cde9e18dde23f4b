"""The sweep runner end to end on the smoke preset: plan, tables, resume after SIGKILL, config changes."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # the fast tier (pytest -m "not slow") leaves these out

REPO = Path(__file__).resolve().parent.parent
CELLS = ["alpha_1", "alpha_10"]


@pytest.fixture(scope="module")
def env(module_tmp):
    root = module_tmp
    e = {**os.environ, "HPE_DATA_DIR": str(root / "tfds"), "HPE_WORKDIR": str(root / "work"), "PYTHONUNBUFFERED": "1"}
    return root, e


def sweep(module, workdir, env, *extra, timeout=600):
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
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)


def test_dry_run_prints_the_plan_without_training(env, tmp_path):
    _, e = env
    r = sweep("alpha_sweep", tmp_path / "w", e, "--dry-run")
    assert r.returncode == 0, r.stderr[-2000:]
    for name in ("alpha_0.5", "alpha_10", "synthetic_heads/occluded_smoke:test", "estimated time"):
        assert name in r.stdout
    assert not (tmp_path / "w" / "alpha_sweep").exists()


def test_sweep_tables_resume_after_sigkill_and_rerun_on_config_change(env):
    root, e = env
    ref = sweep("alpha_sweep", root / "ref", e, "--only", *CELLS)
    assert ref.returncode == 0, ref.stderr[-3000:]
    assert "Generating splits" not in ref.stderr  # it built the sets: --no-progress silences TFDS's bars too
    tables = root / "ref" / "alpha_sweep" / "tables"
    csvs = sorted(tables.glob("*.csv"))
    assert csvs and (tables / csvs[0].with_suffix(".tex").name).exists() and "α = 1 " in ref.stdout
    for c in CELLS:
        m = json.loads((root / "ref" / "alpha_sweep" / c / "seed_0" / "metrics.json").read_text())
        assert m["eval"]["synthetic_heads/occluded_smoke:test"]["count"] == 96
        assert m["versions"]["jax"] and m["device"]["backend"] == "cpu" and m["config"]["alpha"] in (1.0, 10.0)

    # Kill a second run at a random moment, then finish it: the same table.
    delay = random.Random().uniform(4.0, 25.0)
    print(f"SIGKILL after {delay:.1f} s")
    cmd = [
        sys.executable,
        "-m",
        "experiments.alpha_sweep",
        "--preset",
        "smoke",
        "--workdir",
        str(root / "run"),
        "--no-progress",
        "--only",
        *CELLS,
    ]
    p = subprocess.Popen(cmd, cwd=REPO, env=e, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(delay)
    p.send_signal(signal.SIGKILL)
    p.wait()
    again = sweep("alpha_sweep", root / "run", e, "--only", *CELLS)
    assert again.returncode == 0, again.stderr[-3000:]
    for f in csvs:
        assert (root / "run" / "alpha_sweep" / "tables" / f.name).read_text() == f.read_text(), f.name

    # Finished cells are reused; a changed config reruns exactly the changed cell.
    cached = sweep("alpha_sweep", root / "run", e, "--only", *CELLS)
    assert cached.stdout.count("[cached]") == 2, cached.stdout
    changed = sweep("alpha_sweep", root / "run", e, "--only", "alpha_1", "--set", "lr=0.002")
    assert changed.returncode == 0 and "[cached]" not in changed.stdout, changed.stdout + changed.stderr[-2000:]
    m = json.loads((root / "run" / "alpha_sweep" / "alpha_1" / "seed_0" / "metrics.json").read_text())
    assert m["config"]["lr"] == 0.002


def test_sigterm_mid_epoch_checkpoints_the_finished_step_and_the_rerun_gives_the_same_table(env):
    """A scheduler's preemption: SIGTERM mid-epoch finishes the step, checkpoints it and exits 143; the
    rerun resumes from that very step (no periodic checkpoint in between) and gives the same table."""
    root, e = env
    ref_tables = root / "ref" / "alpha_sweep" / "tables"
    if not ref_tables.is_dir():  # the reference sweep of the test above (run it if this one runs alone)
        assert sweep("alpha_sweep", root / "ref", e, "--only", *CELLS).returncode == 0
    bookkeeping = ["--set", "checkpoint_every_steps=1000", "log_every_steps=1"]  # no key change: same table
    cmd = [
        sys.executable,
        "-m",
        "experiments.alpha_sweep",
        "--preset",
        "smoke",
        "--workdir",
        str(root / "term"),
        "--no-progress",
        "--only",
        CELLS[0],
        *bookkeeping,
    ]
    p = subprocess.Popen(cmd, cwd=REPO, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = root / "term" / "alpha_sweep" / CELLS[0] / "seed_0" / "metrics.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline and not (log.exists() and log.read_text().count("\n") >= 3):
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 143, err[-3000:]
    line = [x for x in err.splitlines() if x.startswith("preempted:")]
    assert len(line) == 1 and "stopped by SIGTERM after step" in line[0], err[-3000:]
    stopped = int(line[0].split("after step ")[1].split(";")[0])
    ckpt_dir = root / "term" / "alpha_sweep" / CELLS[0] / "seed_0" / "checkpoints" / "latest"
    assert sorted(int(d.name) for d in ckpt_dir.iterdir() if d.name.isdigit()) == [stopped]
    assert 3 <= stopped < 16  # mid-epoch: 256 examples / batch 16
    again = sweep("alpha_sweep", root / "term", e, "--only", CELLS[0], *bookkeeping)
    assert again.returncode == 0, again.stderr[-3000:]
    m = json.loads((root / "term" / "alpha_sweep" / CELLS[0] / "seed_0" / "metrics.json").read_text())
    assert m["resumed_from"] == stopped
    ref = json.loads((root / "ref" / "alpha_sweep" / CELLS[0] / "seed_0" / "metrics.json").read_text())
    assert m["eval"] == ref["eval"]  # bit-identical to the unbroken run


def test_beta_sweep_teacher_row_and_store(env):
    root, e = env
    r = sweep("beta_sweep", root / "beta", e, "--only", "beta_0.999")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Teacher (trained here on clean faces)" in r.stdout and "β = 0.999" in r.stdout
    store = json.loads((root / "beta" / "beta_sweep" / "teacher_store" / "manifest.json").read_text())
    assert store["count"] == 256 and store["dataset"]["config"] == "clean_smoke"
    # the tables command regenerates the same Markdown from the saved metrics alone
    t = subprocess.run(
        [sys.executable, "-m", "experiments.tables", str(root / "beta" / "beta_sweep")],
        cwd=REPO,
        env=e,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert t.returncode == 0 and "Combined" in t.stdout and "Occ geo" in t.stdout


def test_a_copied_finished_sweep_rerun_with_other_bookkeeping_is_all_cached(env):
    """The issue's reproduction: copy a finished beta_sweep workdir, rerun it with --set num_threads=1."""
    import shutil

    root, e = env
    if not (root / "beta" / "beta_sweep" / "beta_0.999" / "seed_0" / "metrics.json").exists():
        pytest.skip("needs test_beta_sweep_teacher_row_and_store")
    shutil.copytree(root / "beta", root / "beta_copy")
    r = sweep("beta_sweep", root / "beta_copy", e, "--only", "beta_0.999", "--set", "num_threads=1", "conv_path=lax")
    assert r.returncode == 0 and r.stdout.count("[cached]") == 2, r.stdout + r.stderr[-2000:]
    assert not (root / "beta_copy" / "beta_sweep" / "superseded").exists()


def test_unknown_cell_and_missing_sweep_are_clear_errors(env, tmp_path):
    _, e = env
    r = sweep("alpha_sweep", tmp_path / "w", e, "--only", "alpha_3")
    assert r.returncode == 2 and "unknown cell" in r.stderr
    t = subprocess.run(
        [sys.executable, "-m", "experiments.tables", str(tmp_path / "nothing")],
        cwd=REPO,
        env=e,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert t.returncode == 2 and "run a sweep first" in t.stderr


def test_best_is_bolded_only_when_it_beats_the_runner_up_by_more_than_the_seeds_spread():
    from experiments.tables import Table

    def best(rows):
        return Table("t", "t", [("", ["a"])], [(f"r{i}", [m], [s]) for i, (m, s) in enumerate(rows)]).best()

    assert best([(10.0, None), (11.0, None)]) == [10.0]  # one seed: lowest wins
    assert best([(10.0, 0.3), (11.0, 0.5)]) == [10.0]  # 1.0 apart, spread 0.5
    assert best([(10.0, 0.3), (10.4, 0.5), (12.0, 0.1)]) == [None]  # within the runner-up's std
    assert best([(None, None), (9.0, 0.2)]) == [9.0]
