"""hpe_jax.evaluation.results: pairing occluded / clean sets, spoon levels, combined rows and the Markdown writer."""

import pytest

from hpe_jax.evaluation import results

OCC, CLEAN = "b/occluded_smoke:test", "b/clean_smoke:test"


def test_pair_sets_pairs_twins_and_leaves_spoon_levels_out():
    names = [
        OCC,
        "a/occluded:train",
        CLEAN,
        "a/clean:train",
        "pandora/real:test",
        "b/spoon_level_2_smoke:test",
        "c/occluded:test",
        "weird",
    ]
    pairs, single = results.pair_sets(names)
    assert pairs == [("b", OCC, CLEAN), ("a:train", "a/occluded:train", "a/clean:train")]
    # c's occluded set has no clean twin here; names of another shape pass through.
    assert single == ["pandora/real:test", "c/occluded:test", "weird"]
    assert results.severity_levels(["b/spoon_level_2:test", OCC, "b/spoon_level_1:test"]) == [
        (1, "b/spoon_level_1:test"),
        (2, "b/spoon_level_2:test"),
    ]
    assert results.set_kind("b/spoon_level_5_smoke:test") == ("spoon", 5) and results.set_kind("weird") == (
        "other",
        None,
    )


def test_combined_rows_average_the_two_blocks():
    def m(v):
        return {"yaw": v, "pitch": v, "roll": v, "mean": v, "count": 10}

    out = results.combined_rows({OCC: m(10.0), CLEAN: m(4.0), "pandora/real:test": m(1.0)})
    assert list(out) == ["b"] and out["b"]["mean"] == pytest.approx(7.0) and out["b"]["count"] == 20
