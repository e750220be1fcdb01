"""Step-wise normalization, the released "[PT, ...]" string and the released reward-parser rules."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fte_pipeline.scene import trajectory_text as T

#: The raw trajectory of the released answer example (helper.py __main__, curious-vla-formats §1.5).
RAW_EXAMPLE_TEXT = (
    "[PT, (+3.88, +0.11, +0.03), (+7.81, +0.23, +0.02), (+11.80, +0.27, 0.00), (+15.84, +0.19, -0.04), "
    "(+19.94, 0.00, -0.07), (+24.09, -0.28, -0.09), (+28.27, -0.66, -0.11), (+32.48, -1.12, -0.12)]"
)
RAW_EXAMPLE = np.array(
    [[3.88, 0.11, 0.03], [7.81, 0.23, 0.02], [11.80, 0.27, 0.0], [15.84, 0.19, -0.04],
     [19.94, 0.0, -0.07], [24.09, -0.28, -0.09], [28.27, -0.66, -0.11], [32.48, -1.12, -0.12]]
)


def test_released_style_formatting():
    assert T.format_trajectory(RAW_EXAMPLE) == RAW_EXAMPLE_TEXT
    assert [T.format_value(v) for v in (0.004, -0.004, -0.0, 0.005001, -1.2)] == ["0.00", "0.00", "0.00", "+0.01", "-1.20"]


def test_navtrain_normalization_matches_spec_illustration():
    text = T.trajectory_to_text(RAW_EXAMPLE, T.navtrain_stats())
    assert text.startswith("[PT, (+1.02, +1.35, +0.31), (+1.06, +0.59, -0.03), ")
    assert text.endswith(", (+1.31, -0.47, -0.48)]")


def test_round_trip_within_rounding():
    stats = T.navtrain_stats()
    rng = np.random.default_rng(0)
    poses = stats.mean + rng.normal(size=(50, 8, 3)) * stats.std
    for p in poses:
        back = T.text_to_trajectory(json.dumps({"future_trajectory": T.trajectory_to_text(p, stats)}), stats)
        assert np.all(np.abs(back - p) <= T.rounding_tolerance(stats))
    assert np.allclose(T.denormalize(T.normalize(poses, stats), stats), poses)


def test_parser_rules():
    good = json.dumps({"explanation": "x", "future_trajectory": RAW_EXAMPLE_TEXT})
    assert np.allclose(T.parse_trajectory(good), RAW_EXAMPLE)
    # the text after the LAST "future_trajectory" counts
    decoy = '"future_trajectory": "[PT, (1.0, 2.0, 3.0)]" ' + good
    assert np.allclose(T.parse_trajectory(decoy), RAW_EXAMPLE)
    # no quoted key, or a bare key, gives nothing
    assert T.parse_trajectory(RAW_EXAMPLE_TEXT) is None
    assert T.parse_trajectory("future_trajectory: " + RAW_EXAMPLE_TEXT) is None
    # fewer than 8 tuples in the first [...] gives nothing; more than 8 uses the first 8
    seven = RAW_EXAMPLE_TEXT.replace(", (+32.48, -1.12, -0.12)", "")
    assert T.parse_trajectory('"future_trajectory": "' + seven + '"') is None
    nine = RAW_EXAMPLE_TEXT[:-1] + ", (+1.00, +2.00, +3.00)]"
    assert np.allclose(T.parse_trajectory('"future_trajectory": "' + nine + '"'), RAW_EXAMPLE)
    # exponents and leading-dot numbers do not match the released number regex
    exp = RAW_EXAMPLE_TEXT.replace("+3.88", "3.88e0")
    assert T.parse_trajectory('"future_trajectory": "' + exp + '"') is None
    dot = RAW_EXAMPLE_TEXT.replace("+0.11", ".11")
    assert T.parse_trajectory('"future_trajectory": "' + dot + '"') is None
    # a "]" before the tuples ends the list
    assert T.parse_trajectory('"future_trajectory": "[PT] ' + RAW_EXAMPLE_TEXT + '"') is None


def test_find_numeric_triples():
    assert T.find_numeric_triples("keep (1, 2, 3) and [4.0, -5, +6.]") == [("1", "2", "3"), ("4.0", "-5", "+6.")]
    assert T.find_numeric_triples("no triples (x, y, heading) here") == []


def test_stats_schema_and_validation(tmp_path):
    stats = T.navtrain_stats()
    path = tmp_path / "stats.json"
    path.write_text(stats.to_json())
    data = json.loads(path.read_text())
    assert list(data) == ["mean", "std", "num_points"] and data["num_points"] == 103288
    loaded = T.TrajectoryStats.load(path)
    assert np.array_equal(loaded.mean, stats.mean) and np.array_equal(loaded.std, stats.std)
    with pytest.raises(ValueError, match="missing keys"):
        T.TrajectoryStats.from_json_dict({"mean": data["mean"]})
    with pytest.raises(ValueError, match="> 0"):
        T.TrajectoryStats(stats.mean, np.zeros((8, 3)), 1)
    with pytest.raises(ValueError, match=r"\(8, 3\)"):
        T.TrajectoryStats(np.zeros((7, 3)), np.ones((7, 3)), 1)
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match="bad.json"):
        T.TrajectoryStats.load(bad)
    with pytest.raises(ValueError, match="non-finite"):
        T.format_trajectory(np.full((8, 3), np.inf))
