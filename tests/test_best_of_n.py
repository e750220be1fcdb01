"""Best-of-N PDMS: released row filters, per-token max, the average row, CSV output."""

from __future__ import annotations

import pandas as pd
import pytest

from fte_pipeline.rl.best_of_n import AVERAGE_TOKEN, best_of_n, load_run_csv, main


def _run(rows):
    cols = ["valid", "token", "no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
            "time_to_collision_within_bound", "history_comfort"]
    return pd.DataFrame(rows, columns=cols)


def test_best_of_n_hand_computed(tmp_path, capsys):
    run1 = _run([
        (True, "a", 1.0, 1.0, 0.5, 1.0, 1.0),  # (2.5 + 5 + 2) / 12 = 0.791667
        (True, "b", 0.0, 1.0, 1.0, 1.0, 1.0),  # 0
        (True, "average_all", 1.0, 1.0, 1.0, 1.0, 1.0),  # summary rows are dropped
    ])
    run2 = _run([
        (True, "a", 0.5, 1.0, 1.0, 1.0, 1.0),  # 0.5 (NC 0.5 is a factor in PDMS)
        (False, "b", 1.0, 1.0, 1.0, 1.0, 1.0),  # invalid rows are dropped
        (True, "c", 1.0, 1.0, 1.0, 0.0, 1.0),  # 7 / 12
    ])
    paths = [tmp_path / "r1.csv", tmp_path / "r2.csv"]
    run1.to_csv(paths[0], index=False)
    run2.to_csv(paths[1], index=False)
    loaded = [load_run_csv(p) for p in paths]
    assert loaded[0]["pdms_score"].tolist() == pytest.approx([9.5 / 12, 0.0])
    result = best_of_n(loaded).set_index("token")
    assert result.loc["a", "pdms_score"] == pytest.approx(9.5 / 12) and result.loc["a", "ego_progress"] == 0.5
    assert result.loc[AVERAGE_TOKEN, "pdms_score"] == pytest.approx((9.5 / 12 + 0.0 + 7 / 12) / 3)
    assert main([str(p) for p in paths] + ["--out", str(tmp_path / "best.csv")]) == 0
    written = pd.read_csv(tmp_path / "best.csv")
    assert written["token"].iloc[-1] == AVERAGE_TOKEN and "0.458333" in (tmp_path / "best.csv").read_text()
    assert "best-of-2 PDMS = 0.458333 over 3 tokens" in capsys.readouterr().out


def test_missing_columns(tmp_path):
    path = tmp_path / "bad.csv"
    pd.DataFrame({"token": ["a"], "valid": [True]}).to_csv(path, index=False)
    with pytest.raises(ValueError, match="lacks columns"):
        load_run_csv(path)
    with pytest.raises(KeyError, match="pdms"):
        best_of_n([pd.DataFrame({"token": ["a"]})], score_column="pdms")
