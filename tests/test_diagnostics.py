"""Behavioral Diagnostics: hand-computed Quality / Diversity / Performance at k."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from fte_pipeline.rl.diagnostics import behavioral_diagnostics, diagnostics_from_scores, per_scene_diagnostics


def _straight(offset_y: float, speed: float = 2.0) -> np.ndarray:
    """(8, 3) straight trajectory at lateral offset ``offset_y``, ``speed`` m per 0.5 s step."""
    t = np.arange(1, 9, dtype=np.float64)
    return np.stack([speed * t, np.full(8, offset_y), np.zeros(8)], axis=1)


def test_hand_computed_values():
    gt = _straight(0.0)[None]
    # three samples: lateral offsets 1, -2, 3 m (constant over time -> ADE == FDE == |offset difference|)
    samples = np.stack([_straight(1.0), _straight(-2.0), _straight(3.0)])[None]
    pdms = np.array([[0.9, 0.0, 0.6]])
    table = per_scene_diagnostics(samples, gt, pdms)
    assert table.loc[0, "min_ade"] == pytest.approx(1.0) and table.loc[0, "min_fde"] == pytest.approx(1.0)
    # pairs: |1 - -2| = 3, |1 - 3| = 2, |-2 - 3| = 5 -> mean 10 / 3
    assert table.loc[0, "mean_pade"] == pytest.approx(10 / 3) and table.loc[0, "mean_pfde"] == pytest.approx(10 / 3)
    assert table.loc[0, "mean_pdms"] == pytest.approx(0.5)
    # at k = 2 only the first two samples count
    at2 = per_scene_diagnostics(samples, gt, pdms, k=2)
    assert at2.loc[0, "mean_pade"] == pytest.approx(3.0) and at2.loc[0, "mean_pdms"] == pytest.approx(0.45)


def test_ade_differs_from_fde_and_heading_is_ignored():
    gt = _straight(0.0)
    fast = _straight(0.0, speed=2.5)  # error grows 0.5 m per step: ADE = 0.5 * mean(1..8) = 2.25, FDE = 4
    fast[:, 2] = 1.0
    table = per_scene_diagnostics(np.stack([fast, fast])[None], gt[None])
    assert table.loc[0, "min_ade"] == pytest.approx(2.25) and table.loc[0, "min_fde"] == pytest.approx(4.0)
    assert table.loc[0, "mean_pade"] == 0.0 and np.isnan(table.loc[0, "mean_pdms"])


def test_means_over_scenes_and_k1():
    gt = np.stack([_straight(0.0), _straight(0.0)])
    samples = np.stack([np.stack([_straight(1.0), _straight(0.0)]), np.stack([_straight(3.0), _straight(5.0)])])
    summary = behavioral_diagnostics(samples, gt, np.array([[1.0, 1.0], [0.0, 0.5]]))
    assert summary["min_ade"] == pytest.approx((0.0 + 3.0) / 2)
    assert summary["mean_pfde"] == pytest.approx((1.0 + 2.0) / 2)
    assert summary["mean_pdms"] == pytest.approx(0.625) and summary["num_scenes"] == 2 and summary["k"] == 2
    assert np.isnan(behavioral_diagnostics(samples, gt, k=1)["mean_pade"])
    with pytest.raises(ValueError, match="k must be"):
        behavioral_diagnostics(samples, gt, k=3)
    with pytest.raises(ValueError, match=r"\(N, K, 8, 3\)"):
        behavioral_diagnostics(samples[:, :, :4], gt)


def test_from_scores_table():
    rows = []
    for token, offsets in (("a", [1.0, -1.0, 9.0]), ("b", [2.0])):
        rows.append({"token": token, "kind": "human", "poses": _straight(0.0).reshape(-1), "pdms": 0.95})
        for i, off in enumerate(offsets):
            rows.append({"token": token, "kind": "intra" if i % 2 == 0 else "inter", "poses": _straight(off).reshape(-1), "pdms": 0.5})
    summary = diagnostics_from_scores(pd.DataFrame(rows), k=2)
    assert summary["num_scenes"] == 1  # token b has only one candidate
    assert summary["min_ade"] == pytest.approx(1.0) and summary["mean_pade"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="at least 5"):
        diagnostics_from_scores(pd.DataFrame(rows), k=5)
