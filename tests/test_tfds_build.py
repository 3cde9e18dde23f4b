"""Our builders build with TFDS's own ``build`` command (path form and ``--imports`` form), without
TensorFlow, and the pipeline reads what it wrote.

The ``tfds`` launcher itself needs TensorFlow (its ``convert_format`` command uses ``tf.train.Example`` at
import), so docs/datasets.md runs the same ``build`` command through ``python -c`` (``TFDS_BUILD`` below).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DUMMY = REPO / "data_builders" / "aflw2000_3d" / "dummy_data"
# Verbatim in docs/datasets.md (checked below).
TFDS_BUILD = (
    "import sys, simple_parsing; from tensorflow_datasets.scripts.cli import build; "
    "simple_parsing.parse(build.Args, args=sys.argv[1:]).execute()"
)


def _build(tmp_path: Path, *target: str) -> Path:
    data_dir = tmp_path / "tfds"
    cmd = [
        sys.executable,
        "-c",
        TFDS_BUILD,
        *target,
        "--config",
        "clean",
        "--manual_dir",
        str(DUMMY),
        "--data_dir",
        str(data_dir),
        "--file_format",
        "array_record",
    ]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return data_dir


@pytest.mark.parametrize(
    "target",
    [
        ("data_builders/aflw2000_3d",),
        ("aflw2000_3d", "--imports", "data_builders.aflw2000_3d.aflw2000_3d_dataset_builder"),
    ],
    ids=["path", "imports"],
)
@pytest.mark.slow
def test_tfds_build_command_builds_our_builder_and_the_pipeline_reads_it(tmp_path, target):
    from hpe_jax.builds.datasets import open_source

    data_dir = _build(tmp_path, *target)
    files = sorted((data_dir / "aflw2000_3d" / "clean").glob("*/aflw2000_3d-test.array_record-*"))
    assert files, sorted(p.name for p in data_dir.rglob("*"))
    src = open_source("aflw2000_3d/clean:test", data_dir, build=False)
    assert len(src) == len(list((DUMMY / "AFLW2000").glob("*.jpg")))
    assert {"image", "yaw", "pitch", "roll"} <= set(src[0])


def test_the_datasets_guide_shows_the_build_command():
    readme = (REPO / "docs" / "datasets.md").read_text()
    assert TFDS_BUILD in readme
    assert "data_builders/aflw2000_3d --config clean --manual_dir" in readme
    assert "--imports data_builders.aflw2000_3d.aflw2000_3d_dataset_builder" in readme
