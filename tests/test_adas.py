"""ADAS: merge rules, group statistics, the three released filter stages, the paper variant, outputs."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from fte_pipeline.rl.adas import ADASConfig, adas_filter, group_stats, main, merge_rollouts


def _rollouts() -> pd.DataFrame:
    groups = {
        "a": [1.0] * 16 + [0.0] * 16,  # p = 0.5, std == Bernoulli std -> kept
        "b": [0.9] * 32,  # std 0 -> stage 1 drops it
        "c": [1.0] * 31 + [0.0],  # p = 0.97 -> all-same groups too likely (0.78 > 0.1)
        "e": [0.5] * 16 + [0.0] * 16,  # p = mean / range = 0.25 / 0.5 = 0.5 -> kept
        "f": [0.8] * 16 + [0.3] * 16,  # p = 0.55 / 0.5 = 1.1 (released quirk: not (mean - min) / range)
        "g": [1.0] * 16 + [0.0] * 8 + [0.5] * 8,  # p = 0.625 passes stage 2, but std is not Bernoulli-like
    }
    rows = [(t, v, v / 2) for t, vs in groups.items() for v in vs]
    return pd.DataFrame(rows, columns=["token", "pdms", "pdms_scaled"])


def test_group_stats_columns_and_values():
    stats = group_stats(_rollouts()).set_index("token")
    assert list(stats.reset_index().columns) == [
        "token", "group_size", "pdms_mean", "pdms_std", "pdms_range", "pdms_scaled_mean", "pdms_scaled_std", "pdms_scaled_range",
    ]
    assert stats.loc["a", "group_size"] == 32
    assert stats.loc["a", "pdms_std"] == pytest.approx(np.sqrt(8 / 31))  # sample std, ddof = 1
    assert stats.loc["a", "pdms_scaled_range"] == pytest.approx(0.5)


def test_released_filter_hand_computed():
    out = adas_filter(group_stats(_rollouts())).set_index("token")
    assert out["keep"].to_dict() == {"a": True, "b": False, "c": False, "e": True, "f": False, "g": False}
    assert out.loc["a", "diversity"] == pytest.approx(2 * 0.5**8)
    assert out.loc["a", "predicted_std"] == pytest.approx(np.sqrt(16 * 16 / (32 * 31)))
    assert out.loc["f", "p_est"] == pytest.approx(1.1)
    # g: k = round(0.625 * 32) = 20 -> sqrt(20 * 12 / 992) = 0.4919 vs sample std 0.4212: 17 % off
    assert out.loc["g", "predicted_std"] == pytest.approx(np.sqrt(240 / 992))
    assert out.loc["g", "pdms_std"] == pytest.approx(np.sqrt(5.5 / 31))
    assert adas_filter(group_stats(_rollouts()), ADASConfig(eps_conf=0.2)).set_index("token").loc["g", "keep"]


def test_paper_mode_differs_on_offset_groups():
    out = adas_filter(group_stats(_rollouts()), ADASConfig(mode="paper")).set_index("token")
    assert out.loc["f", "p_est"] == pytest.approx(0.55) and out.loc["f", "keep"]  # p = mean / r_max
    assert out.loc["a", "keep"] and not out.loc["c", "keep"]
    with pytest.raises(ValueError, match="mode"):
        adas_filter(group_stats(_rollouts()), ADASConfig(mode="other"))


def test_merge_and_cli_outputs(tmp_path, capsys):
    roll = _rollouts()
    roll["valid"] = "true"
    first, second = roll.iloc[:100].copy(), roll.iloc[100:].copy()
    second.loc[second.index[0], "valid"] = "false"
    first.to_csv(tmp_path / "adas_scores_0.csv", index=False)
    second.to_csv(tmp_path / "adas_scores_1.csv", index=False)
    pd.DataFrame({"token": ["average_all_frames"], "pdms": [0.5], "pdms_scaled": [0.5], "valid": ["true"]}).to_csv(
        tmp_path / "adas_scores_2.csv", index=False
    )
    pd.DataFrame({"token": ["zzz"], "pdms": [1.0], "pdms_scaled": [1.0]}).to_csv(tmp_path / "group_stats_old.csv", index=False)
    merged = merge_rollouts(tmp_path.glob("*.csv"))
    assert len(merged) == len(roll) - 1 and "average_all_frames" not in set(merged["token"]) and "zzz" not in set(merged["token"])
    assert main(["--infer-folder", str(tmp_path)]) == 0
    assert (tmp_path / "group_stats_filtered_0.1.txt").read_text() == "a\ne\n"
    kept = pd.read_csv(tmp_path / "group_stats_filtered_0.1.csv")
    assert kept["token"].tolist() == ["a", "e"] and "kept 2 of 6" in capsys.readouterr().out
    with pytest.raises(ValueError, match="no rollout CSVs"):
        merge_rollouts([])
