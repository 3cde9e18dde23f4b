"""The transcribed targets: the paper's tables and the official notebooks' printed outputs, checked
against each other where the paper copied them and against the official repository where it is at hand."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

from experiments.paper_results import (
    NOTEBOOK,
    PAIRS,
    SEVERITY,
    notebook_pairs_row,
    notebook_severity_row,
)

REPO = Path(__file__).resolve().parent.parent
# A git clone of Jose-Celestino/OcclusionHPE (plain or bare), to check the transcription against.
OFFICIAL_REPO = os.environ.get("HPE_OFFICIAL_REPO")


def test_where_the_paper_copied_the_notebook_they_agree_and_where_it_did_not_they_differ():
    paper = PAIRS["beta_sweep"]
    nb_biwi, nb_aflw = notebook_pairs_row("biwi_kinect"), notebook_pairs_row("aflw2000_3d")
    # BIWI occluded (and clean yaw, roll): the paper prints the notebook's values.
    assert [round(v, 3) for v in nb_biwi[:3]] == list(paper["biwi_kinect"]["β = 0.999"][:3])
    assert round(nb_biwi[4], 3) == paper["biwi_kinect"]["β = 0.999"][4]
    assert round(nb_biwi[6], 3) == paper["biwi_kinect"]["β = 0.999"][6]
    # The three differences: the paper's own.
    assert [round(v, 3) for v in nb_aflw[:3]] == [4.645, 6.165, 4.747]
    assert paper["aflw2000_3d"]["β = 0.999"][:3] == (4.741, 6.254, 4.765)
    assert [round(v, 3) for v in nb_aflw[4:7]] == [3.737, 5.416, 3.967]
    assert paper["aflw2000_3d"]["β = 0.999"][4:7] == (3.813, 5.420, 4.003)
    assert round(nb_biwi[5], 3) == 4.586 and paper["biwi_kinect"]["β = 0.999"][5] == 4.186
    # The severity table's LSR row is the mean of the notebook's three angles per level (BIWI: every level).
    assert [round(v, 3) for v in notebook_severity_row("biwi_kinect")] == pytest.approx(
        SEVERITY["biwi_kinect"]["LSR"], abs=1.5e-3
    )
    assert notebook_pairs_row("no_such_builder") is None and notebook_severity_row("no_such_builder") is None


def _printed(nb: dict, cell: int) -> tuple[float, float, float]:
    """The yaw, pitch and roll a notebook cell (numbered from 1) printed."""
    text = "".join("".join(o.get("text", "")) for o in nb["cells"][cell - 1].get("outputs", []))
    return tuple(float(v) for v in re.findall(r"(?:Yaw|Pitch|Roll):\s+([\d.]+)", text))


def test_the_transcription_matches_the_official_notebooks_where_the_repository_is_at_hand():
    if not OFFICIAL_REPO or not Path(OFFICIAL_REPO).is_dir():
        pytest.skip("$HPE_OFFICIAL_REPO (a git clone of Jose-Celestino/OcclusionHPE) is not set")
    for builder, entries in NOTEBOOK.items():
        for angles, where in [entries["occluded"], entries["clean"], *entries["levels"]]:
            name, cell = re.fullmatch(r"(\S+\.ipynb) cell (\d+), In\[\d+\]", where).groups()
            nb = json.loads(subprocess.check_output(["git", "-C", OFFICIAL_REPO, "show", f"HEAD:{name}"]))
            assert _printed(nb, int(cell)) == angles, (builder, where)
