"""Real AV2 sample scenes (data/sample, via the ingest windowing): the logged human scores high, and
perturbations of it lose exactly the sub-metric they should."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fte_pipeline.scoring.api import ScorerConfig, score_human, score_trajectories

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "av2"
pytestmark = pytest.mark.skipif(not SAMPLE.exists(), reason="data/sample/av2 not present")
NO_FILTER = ScorerConfig(human_penalty_filter=False)


@pytest.fixture(scope="module")
def scenes():
    from fte_pipeline.sources.registry import get_adapter
    from fte_pipeline.sources.windowing import cut_windows

    adapter = get_adapter("av2")
    out = []
    for item in adapter.discover(SAMPLE):
        out += cut_windows(adapter.load(item))[0][::3]
    return out


def test_human_scores_high(scenes):
    rows = [score_human(s, NO_FILTER).iloc[0] for s in scenes]
    assert all(r.nc == 1.0 and r.dac == 1.0 and r.valid for r in rows)
    assert np.mean([r.pdms for r in rows]) > 0.85
    assert np.mean([r.epdms for r in rows]) > 0.8


def test_perturbed_human_loses_the_right_metric(scenes):
    moving = [s for s in scenes if np.hypot(*s.ego.future_poses[-1, :2]) > 15.0]
    assert moving
    for scene in moving[:4]:
        gt = np.asarray(scene.ego.future_poses)
        human = score_human(scene, NO_FILTER).iloc[0]
        left, right = gt.copy(), gt.copy()
        left[:, 1] += np.linspace(4.0, 40.0, 8)  # swerve far off to the left / right
        right[:, 1] -= np.linspace(4.0, 40.0, 8)
        freeze = np.zeros_like(gt)
        df = score_trajectories(scene, np.stack([freeze, left, right]), None, NO_FILTER)
        off = df.iloc[1:][df.dac[1:] == 0.0]
        assert len(off), scene.token  # at least one side leaves the drivable area
        assert (off.pdms == 0.0).all() and (off.epdms == 0.0).all(), scene.token
        df = df.iloc[[0]]
        assert df.nc[0] == 1.0 and df.dac[0] == 1.0, scene.token  # standing still hits nothing ...
        assert df.ep[0] < 0.5 and df.ep[0] < human.ep, scene.token  # ... but makes little progress (it must brake first)


def test_driving_into_a_vehicle_ahead_is_a_collision(scenes):
    checked = 0
    for scene in scenes:
        ag = scene.agents
        t4 = 15 + 40
        for i in range(len(ag)):
            if ag.types[i] != "vehicle" or not ag.valid[i, 15:t4 + 1].all():
                continue
            x, y = ag.poses[i, t4, :2]
            if not (8.0 < x < 40.0 and abs(y) < 1.0 and ag.poses[i, 15, 0] > 6.0):  # ahead at t0 and at 4 s
                continue
            tgt = np.array([x, y]) + 6.0 * np.array([x, y]) / np.hypot(x, y)  # rear axle beyond its centre
            s = np.arange(1, 9) / 8
            traj = np.stack([tgt[0] * s, tgt[1] * s, np.full(8, np.arctan2(tgt[1], tgt[0]))], 1)
            row = score_trajectories(scene, traj[None], None, NO_FILTER).iloc[0]
            assert row.nc == 0.0 and row.pdms == 0.0, scene.token
            checked += 1
            break
    if checked == 0:
        pytest.skip("no vehicle ahead in the sample scenes")
