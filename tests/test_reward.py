"""Spanning Driving Reward: hand-computed values for both variants, gates, the text entry point."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from fte_pipeline.scene.trajectory_text import TrajectoryStats, text_to_trajectory
from fte_pipeline.scoring.reward import focal, spanning_driving_reward, text_rewards


def _table(**cols) -> pd.DataFrame:
    base = {"nc": 1.0, "dac": 1.0, "ddc": 1.0, "tlc": 1.0, "ep": 1.0, "ttc": 1.0, "hc": 1.0, "lk": 1.0}
    n = max(len(v) if isinstance(v, list) else 1 for v in cols.values()) if cols else 1
    data = {k: cols.get(k, [v] * n) for k, v in base.items()}
    data = {k: v if isinstance(v, list) else [v] * n for k, v in data.items()}
    return pd.DataFrame(data)


def test_focal_transform():
    assert focal(np.array([0.5]), 0.6)[0] == pytest.approx(1 - 0.5**0.6)
    assert focal(np.array([1.7, -0.2]), 0.6).tolist() == [1.0, 0.0]  # clipped to [0, 1] first


def test_pdms_variant_hand_computed():
    # EP 0.5 / 0.9 / 0.99 with TTC = HC = 1: (5 (1 - (1 - EP)^0.6) + 5 + 2) / 12 (spec: 0.725, 0.895, 0.974)
    sdr = spanning_driving_reward(_table(ep=[0.5, 0.9, 0.99]))
    expected = [(5 * (1 - 0.5**0.6) + 7) / 12, (5 * (1 - 0.1**0.6) + 7) / 12, (5 * (1 - 0.01**0.6) + 7) / 12]
    np.testing.assert_allclose(sdr, expected, rtol=1e-12)
    np.testing.assert_allclose(sdr, [0.725103, 0.895338, 0.973710], atol=1e-6)
    # TTC = 0 is not a gate: (5 * 1 + 0 + 2) / 12
    assert spanning_driving_reward(_table(ttc=[0.0]))[0] == pytest.approx(7 / 12)
    # HC has gamma 1: a failed history comfort costs exactly 2/12
    assert spanning_driving_reward(_table(hc=[0.0]))[0] == pytest.approx(10 / 12)


def test_pdms_variant_hard_gate():
    sdr = spanning_driving_reward(_table(nc=[0.0, 0.5, 1.0, 1.0], dac=[1.0, 1.0, 0.0, 1.0], ddc=[0.0, 0.0, 0.0, 0.0]))
    # NC 0 -> 0; NC 0.5 passes unscaled; DAC 0 -> 0; DDC is not a gate of the released reward
    assert sdr.tolist() == [0.0, 1.0, 0.0, 1.0]


def test_epdms_variant_hand_computed():
    # gates multiplied (DDC 0.5 halves it), terms EP, TTC, HC, LK with gammas 0.5, 0.5, 1, 1 over 14
    table = _table(ep=[0.25, 1.0, 1.0, 0.64], ddc=[0.5, 1.0, 1.0, 1.0], lk=[0.0, 1.0, 1.0, 1.0], tlc=[1.0, 0.0, 1.0, 1.0])
    table.loc[2, "nc"] = 0.5
    sdr = spanning_driving_reward(table, "epdms")
    first = 0.5 * (5 * (1 - 0.75**0.5) + 5 + 2 + 0) / 14
    fourth = (5 * (1 - 0.36**0.5) + 9) / 14  # 1 - 0.6 = 0.4 -> (2 + 9) / 14
    np.testing.assert_allclose(sdr, [first, 0.0, 0.5, fourth], rtol=1e-12)
    assert first == pytest.approx(0.273924, abs=1e-6) and fourth == pytest.approx(11 / 14)


def test_nan_and_invalid_rows():
    table = _table(ep=[np.nan, np.nan, 1.0], nc=[1.0, 0.0, 1.0])
    table["valid"] = [True, True, False]
    sdr = spanning_driving_reward(table)
    assert np.isnan(sdr[0])  # a missing term without a failed gate is not scored
    assert sdr[1] == 0.0 and sdr[2] == 0.0  # a failed gate wins; invalid rows get the documented zero
    with pytest.raises(KeyError, match="lk"):
        spanning_driving_reward(table.drop(columns=["lk"]), "epdms")
    with pytest.raises(ValueError, match="unknown SDR variant"):
        spanning_driving_reward(table, "pdms_v3")


ANSWER = (
    '{"critical_objects": {"nearby_vehicle": "yes"}, "explanation": "Keep the lane [sic].", '
    '"meta_behaviour": {"speed": "keep", "command": "lane_follow"}, "future_trajectory": '
    '"[PT, (+1.00, 0.00, -0.50), (+1.00, 0.00, 0.00), (+1.00, 0.00, 0.00), (+1.00, 0.00, 0.00), '
    '(+1.00, 0.00, 0.00), (+1.00, 0.00, 0.00), (+1.00, 0.00, 0.00), (+2.00, -1.25, 0.00)]"}'
)


def test_text_rewards_batched_by_token():
    stats = TrajectoryStats(np.full((8, 3), 2.0), np.full((8, 3), 0.5), 3)
    calls = []

    def scorer(token, poses):
        calls.append((token, poses.shape))
        if token == "bad":
            raise KeyError(token)
        return np.stack([poses[:, 0, 0] / 10, poses[:, 0, 0] / 20], axis=1)

    samples = [
        {"response": ANSWER, "ground_truth": {"token": "a"}},
        {"response": "garbage", "ground_truth": {"token": "a"}},
        {"response": ANSWER, "ground_truth": {"token": "a"}},
        {"response": ANSWER, "ground_truth": {"token": "bad"}},
        {"response": ANSWER.replace("(+2.00, -1.25, 0.00)", ""), "ground_truth": {"token": "a"}},  # 7 tuples
    ]
    out = text_rewards(samples, scorer, stats)
    x0 = text_to_trajectory(ANSWER, stats)[0, 0]
    assert x0 == pytest.approx(2.5)  # 1.00 * 0.5 + 2.0
    assert out[0] == {"overall": pytest.approx(x0 / 20), "format": 1.0, "accuracy": pytest.approx(x0 / 20), "pdms": pytest.approx(x0 / 10)}
    assert out[2] == out[0]
    zero = {"overall": 0.0, "format": 0.0, "accuracy": 0.0, "pdms": 0.0}
    assert out[1] == zero and out[3] == zero and out[4] == zero
    assert sorted(calls) == [("a", (2, 8, 3)), ("bad", (1, 8, 3))]  # one call per token
