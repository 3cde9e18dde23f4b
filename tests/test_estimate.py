"""The dry-run's time estimate: its rate comes from the last train-step benchmark where there is one, else
from the documented constant, and the plan says which."""

from __future__ import annotations

import json

from experiments import estimate


def _doc(tmp_path, rows, date="2026-12-19T12:00+00:00"):
    f = tmp_path / "train_step.json"
    f.write_text(json.dumps({"benchmark": "train_step", "machine": {"date": date}, "rows": rows}))
    return f


def test_the_measured_rate_per_depth_is_the_largest_batch_scaled_by_area(tmp_path, monkeypatch):
    f = _doc(
        tmp_path,
        [
            {"backend": "cpu", "depth": 18, "size": 64, "batch": 16, "images_per_s": 50.0},
            {"backend": "cpu", "depth": 18, "size": 64, "batch": 32, "images_per_s": 80.0},
            {"backend": "gpu", "depth": 50, "size": 224, "batch": 128, "images_per_s": 900.0},
        ],
    )
    monkeypatch.setattr(estimate, "TRAIN_STEP_JSON", f)
    table, source = estimate.measured_throughput(f)
    assert table == {18: (64, 80.0)} and "train_step.json (2026-12-19" in source
    monkeypatch.setattr(estimate, "measured_throughput", lambda: (table, source))
    rate, said = estimate.throughput("cpu", 18, 32)
    assert rate == 320.0 and "model-only step in train_step.json" in said  # 4x the pixels per image less
    rate, said = estimate.throughput("cpu", 50, 224)  # no measured ResNet-50: the constant
    assert rate == estimate.THROUGHPUT["cpu"][50][1] and "THROUGHPUT" in said
    assert "THROUGHPUT" in estimate.throughput("gpu", 18, 224)[1]  # GPUs: never a CPU figure


def test_a_missing_or_damaged_document_falls_back_to_the_constant(tmp_path):
    assert estimate.measured_throughput(tmp_path / "none.json") is None
    (tmp_path / "bad.json").write_text("{")
    assert estimate.measured_throughput(tmp_path / "bad.json") is None
