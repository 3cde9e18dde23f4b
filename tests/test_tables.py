"""Sweep tables from saved metrics: three decimals, geodesic columns (– for old results), the paper
layout, and the paper's own rows only beside runs on the real test sets."""

from __future__ import annotations

import json

import pytest

from experiments import tables
from experiments.paper_results import PAIRS, SEVERITY


def _metrics(offset: float, geodesic: bool = True) -> dict:
    m = {
        "yaw": 1.0 + offset,
        "pitch": 2.0 + offset,
        "roll": 3.0 + offset,
        "mean": 2.0 + offset,
        "count": 10,
        "dropped": 0,
    }
    if geodesic:
        m.update(geodesic_mean=4.0 + offset, geodesic_median=3.5 + offset)
    return m


def write_sweep(root, sweep: str, builder: str, split: str = "test", *, geodesic=(True, False)):
    """A beta-sweep-shaped result folder: the teacher and two cells on ``builder``'s occluded / clean sets."""
    sets = (f"{builder}/occluded:{split}", f"{builder}/clean:{split}")
    cells = [("beta_0", "β = 0", 0.0), ("beta_0.999", "β = 0.999", 0.999)]
    root.mkdir(parents=True)
    (root / "plan.json").write_text(
        json.dumps(
            {
                "sweep": sweep,
                "teacher_row": True,
                "tables": ["pairs"],
                "cells": [{"name": n, "label": l, "dir": n, "value": v} for n, l, v in cells],
            }
        )
    )
    for i, d in enumerate(["teacher"] + [c[0] for c in cells]):
        (root / d).mkdir()
        ev = {s: _metrics(0.1234 * i + j, geodesic[i % 2]) for j, s in enumerate(sets)}
        (root / d / "metrics.json").write_text(json.dumps({"eval": ev}))
    return root


def test_blocks_layout_three_decimals_geodesic_and_dash_for_old_results(tmp_path):
    root = write_sweep(tmp_path / "beta_sweep", "beta_sweep", "synthetic_heads")
    (t,) = tables.build_tables(root)
    assert [g for g, _ in t.groups] == ["Occluded", "Non-occluded", ""] and len(t.groups[0][1]) == 6
    md = tables.to_markdown(t)
    teacher = next(l for l in md.splitlines() if l.startswith("| Teacher"))
    assert "| **1.000** | **2.000** | **3.000** | **2.000** | **4.000** | **3.500** |" in teacher  # the best
    old = next(l for l in md.splitlines() if l.startswith("| β = 0 |"))  # saved without geodesic figures
    assert old.count("–") == 4 and "1.123" in old
    assert "(paper)" not in md and not t.reference  # the synthetic world: no paper rows
    assert "One seed per row: bold marks the lowest value" in md  # one run per row: no spread to test


def test_several_seeds_print_mean_and_std_without_the_one_seed_note(tmp_path):
    root = write_sweep(tmp_path / "beta_sweep", "beta_sweep", "synthetic_heads")
    plan, rows = tables.load_rows(root)
    for r in rows:  # a second seed per row, 0.5 deg worse
        r.runs.append({"eval": {s: {k: v + 0.5 for k, v in m.items()} for s, m in r.runs[0]["eval"].items()}})
    (t,) = tables.pairs_tables(plan, rows)
    md = tables.to_markdown(t)
    assert "One seed" not in md and "1.250 ± 0.250" in md  # the teacher's yaw: mean and std of 1.0, 1.5


def test_paper_layout_and_the_papers_rows_on_the_real_sets(tmp_path):
    root = write_sweep(tmp_path / "beta_sweep", "beta_sweep", "biwi_kinect", "test_01_05")
    (t,) = tables.build_tables(root, layout="paper")
    heads = [c for _, cs in t.groups for c in cs]
    assert heads[:9] == [*tables.ANGLE_HEAD, *tables.ANGLE_HEAD, "Combined avg"] and len(heads) == 13
    md = tables.to_markdown(t)
    paper = PAIRS["beta_sweep"]["biwi_kinect"]["β = 0.999"]
    row = next(l for l in md.splitlines() if l.startswith("| β = 0.999 (paper) |"))
    cells = [c.strip() for c in row.strip("|").split("|")][1:]
    assert cells[:9] == [f"{v:.3f}" for v in paper] and cells[9:] == ["–"] * 4
    assert "| Hopenet (paper) |" in md and "**" not in row  # reference rows are never the bold best
    assert "| β = 0.999 |" in md  # this run's row beside it
    with pytest.raises(ValueError, match="layout"):
        tables.build_tables(root, layout="wide")


def test_severity_tables_carry_the_papers_table_6(tmp_path):
    root = tmp_path / "severity_sweep"
    root.mkdir()
    levels = [f"aflw2000_3d/spoon_level_{k}:test" for k in range(1, 7)]
    (root / "plan.json").write_text(
        json.dumps(
            {
                "sweep": "severity_sweep",
                "teacher_row": False,
                "tables": ["severity"],
                "cells": [{"name": "lsr", "label": "LSR", "dir": "lsr"}],
            }
        )
    )
    (root / "lsr").mkdir()
    (root / "lsr" / "metrics.json").write_text(json.dumps({"eval": {s: _metrics(k) for k, s in enumerate(levels)}}))
    mae, geo = tables.build_tables(root)
    md = tables.to_markdown(mae)
    assert "| LSR (paper) | " + " | ".join(f"{v:.3f}" for v in SEVERITY["aflw2000_3d"]["LSR"]) + " |" in md
    assert "| LSR | 2.000 | 3.000 |" in md and not geo.reference and "4.000" in tables.to_markdown(geo)


def test_the_terminal_table_fits_100_columns_with_the_summary_columns(tmp_path):
    root = write_sweep(tmp_path / "beta_sweep", "beta_sweep", "synthetic_heads")
    plan, rows = tables.load_rows(root)
    rows[0].label = "Teacher (pretrained here on clean faces)"  # the longest label a sweep prints
    (t,) = tables.pairs_tables(plan, rows)
    text = tables.to_text(t)
    assert max(map(len, text.splitlines())) <= 100
    head = next(l for l in text.splitlines() if l.startswith("Method"))
    assert head.split() == ["Method", "Occ", "avg", "Occ", "geo", "Clean", "avg", "Clean", "geo", "Combined"]
    teacher = next(l for l in text.splitlines() if l.startswith("Teacher")).split()
    assert teacher[-5:] == ["2.000*", "4.000*", "3.000*", "5.000*", "2.500*"]  # occ 2.0 / clean 3.0 -> combined 2.5
    for r in rows:  # seeds whose stds no longer fit: the means alone, and the table says so
        r.runs.append({"eval": {s: {k: v + 0.5 for k, v in m.items()} for s, m in r.runs[0]["eval"].items()}})
    text = tables.to_text(tables.pairs_tables(plan, rows)[0])
    assert max(map(len, text.splitlines())) <= 100 and "±" not in text.split("\n\n")[1]
    assert "their stds are in the files" in text


def test_write_tables_prints_text_and_writes_the_full_markdown(tmp_path):
    root = write_sweep(tmp_path / "beta_sweep", "beta_sweep", "synthetic_heads")
    printed = tables.write_tables(root)
    md = (root / "tables" / "beta_sweep_synthetic_heads.md").read_text()
    assert "|" not in printed and md.count("|") > 40 and "Geo median" in md
    assert str(root / "tables" / "beta_sweep_synthetic_heads.md") in printed


@pytest.mark.parametrize(
    "damage, problem",
    [
        (lambda rec: {k: v for k, v in rec.items() if k != "eval"}, "no 'eval' results"),
        (lambda rec: {"eval": {s: {**m, "mean": "abc"} for s, m in rec["eval"].items()}}, "mean is 'abc'"),
        (lambda rec: {"eval": {s: {**m, "mean": float("nan")} for s, m in rec["eval"].items()}}, "mean is nan"),
        (lambda rec: {"eval": {s: {**m, "yaw": float("inf")} for s, m in rec["eval"].items()}}, "yaw is inf"),
    ],
)
def test_a_damaged_or_non_finite_result_is_one_error_naming_it_and_writes_no_table(tmp_path, capsys, damage, problem):
    """Issue 38: a KeyError / TypeError traceback, or a table of nan, from one bad metrics.json."""
    root = write_sweep(tmp_path / "beta_sweep", "beta_sweep", "synthetic_heads")
    bad = root / "beta_0" / "metrics.json"
    bad.write_text(json.dumps(damage(json.loads(bad.read_text()))))
    assert tables.main([str(root)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {bad}: damaged (") and problem in err[0], err
    assert not (root / "tables").exists()


def test_tables_that_cannot_be_written_are_one_error_and_leave_no_partial_file(tmp_path, capsys, monkeypatch):
    """Issue 38: a full disk left a 0-byte .md and a traceback."""
    import errno
    from pathlib import Path

    root = write_sweep(tmp_path / "beta_sweep", "beta_sweep", "synthetic_heads")
    real_write = Path.write_text

    def full_disk(self, data, *a, **k):
        if self.suffix == ".md" or ".md.tmp" in self.name:
            real_write(self, data[:0])  # the bytes that made it before the disk filled up
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return real_write(self, data, *a, **k)

    monkeypatch.setattr(Path, "write_text", full_disk)
    assert tables.main([str(root)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "No space left on device" in err[0], err
    assert not [p for p in (root / "tables").iterdir() if p.suffix == ".md" or ".tmp" in p.name]


def test_a_cell_without_a_finished_result_is_named_under_the_table(tmp_path):
    """Issue 38: a failed cell was left out of the final table with no note."""
    root = write_sweep(tmp_path / "beta_sweep", "beta_sweep", "synthetic_heads")
    (root / "beta_0" / "metrics.json").unlink()
    (t,) = tables.build_tables(root)
    md = tables.to_markdown(t)
    assert "| β = 0 |" not in md and "Not in this table, no finished result yet: β = 0." in md
