"""The README's two set-up commands: CI runs the test one verbatim, and the run one names a real module."""

import importlib
import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def readme_blocks(heading):
    text = (REPO / "README.md").read_text()
    section = text.split(f"## {heading}", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.*?)```", section, re.S)


def test_ci_runs_the_readme_test_command_verbatim():
    (cmd,) = [b.strip() for b in readme_blocks("Set up and test")]
    ci = (REPO / ".ci" / "run").read_text()
    assert cmd in ci.splitlines(), f"{cmd!r} not a line of .ci/run"
    assert '"$rc" -eq 5' in ci  # pytest's 'no tests collected' fails CI
    lint = [cmd.index(step) for step in ("ruff format --check .", "ruff check .", "shellcheck ")]
    assert max(lint) < cmd.index("pytest"), cmd  # the lint runs first: seconds, before half an hour of tests


def test_the_readme_names_the_fast_tier_and_it_is_a_real_marker():
    text = (REPO / "README.md").read_text()
    assert 'pytest -n 2 -m "not slow"' in text
    assert "slow:" in (REPO / "pyproject.toml").read_text()


def test_run_command_names_an_importable_entry_point():
    (cmd,) = [b.strip() for b in readme_blocks("Set up and run")]
    module = re.search(r"python -m ([\w.]+)", cmd.split("&&")[-1]).group(1)
    mod = importlib.import_module(module)
    assert hasattr(mod, "SWEEP")
