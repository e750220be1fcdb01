"""stats: per-step mean/std in the released schema over GT or GT + expansions, or the released navtrain stats."""

from __future__ import annotations

import json

import numpy as np
import pytest

from export_fixtures import answer_json, cot_table, straight, write_upstream
from fte_pipeline.export.stats import compute_stats
from fte_pipeline.scene.trajectory_text import NAVTRAIN_NUM_POINTS, TrajectoryStats, navtrain_stats
from fte_pipeline.runner.executor import run_stage


def _cot(rng, token, n_exp):
    rows = [{"token": token, "candidate_id": f"{token}:human", "kind": "human", "poses": straight(rng.uniform(2, 10), rng.normal())}]
    for j in range(n_exp):
        rows.append({"token": token, "candidate_id": f"{token}:x:{j}", "kind": "intra", "poses": straight(rng.uniform(2, 10), rng.normal(), 0.1)})
    for r in rows:
        r["answer"] = answer_json("[PT]")
    return rows


def test_compute_stats():
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(40, 8, 3))
    s = compute_stats(poses)
    assert np.allclose(s.mean, poses.mean(0)) and np.allclose(s.std, poses.std(0)) and s.num_points == 40
    assert np.allclose(compute_stats(poses, ddof=1).std, poses.std(0, ddof=1))
    assert np.all(compute_stats(np.zeros((3, 8, 3)), min_std=0.01).std == 0.01)
    with pytest.raises(ValueError, match="ddof"):
        compute_stats(np.zeros((1, 8, 3)), ddof=1)
    with pytest.raises(ValueError, match="non-finite"):
        compute_stats(np.full((2, 8, 3), np.nan))


def test_fingerprint_depends_on_values_not_layout(tmp_path):
    s = navtrain_stats()
    path = tmp_path / "s.json"
    path.write_text(json.dumps(s.to_json_dict()))  # one line, unlike stats.json's indent=2
    assert TrajectoryStats.load(path).fingerprint() == s.fingerprint() and s.fingerprint().startswith("sha256:")
    moved = TrajectoryStats(s.mean + np.eye(8, 3) * 1e-9, s.std, s.num_points)
    assert moved.fingerprint() != s.fingerprint()
    assert TrajectoryStats(s.mean, s.std, s.num_points - 1).fingerprint() != s.fingerprint()


def test_stage_gt_vs_expansions_and_navtrain(tmp_path):
    rng = np.random.default_rng(1)
    run = tmp_path / "run"
    rows0, rows1 = _cot(rng, "a" * 16, 3), _cot(rng, "b" * 16, 2)
    bad = dict(rows1[1], poses=np.full((8, 3), np.nan), candidate_id="bad")
    write_upstream(run, "cot", {"cot-00000-of-00002.parquet": cot_table(rows0), "cot-00001-of-00002.parquet": cot_table(rows1 + [bad])})
    all_poses = np.stack([r["poses"] for r in rows0 + rows1])
    gt_poses = np.stack([rows0[0]["poses"], rows1[0]["poses"]])

    refused = run_stage("stats", run, {"trajectories": "gt+expansions"}, show_progress=False)
    assert refused["status"] != "complete" and not (run / "stats" / "stats.json").exists()
    m = run_stage("stats", run, {"trajectories": "gt+expansions", "allow_few_points": True}, show_progress=False)
    text = (run / "stats" / "stats.json").read_text()
    data = json.loads(text)
    assert list(data) == ["mean", "std", "num_points"] and data["num_points"] == 7
    assert np.allclose(data["mean"], all_poses.mean(0)) and np.allclose(data["std"], np.maximum(all_poses.std(0), 1e-3))
    assert m["num_failures"] == 1 and m["failures"][0]["field"] == "poses"
    prov = json.loads((run / "stats" / "stats_provenance.json").read_text())
    assert prov["fingerprint"] == TrajectoryStats.load(run / "stats" / "stats.json").fingerprint()
    assert prov["num_points"] == 7 and prov["below_min_points"] and prov["trajectories"] == "gt+expansions"

    run_stage("stats", run, {"trajectories": "gt", "min_points": 2}, show_progress=False)
    data = json.loads((run / "stats" / "stats.json").read_text())
    assert data["num_points"] == 2 and np.allclose(data["mean"], gt_poses.mean(0))
    prov2 = json.loads((run / "stats" / "stats_provenance.json").read_text())
    assert not prov2["below_min_points"] and prov2["fingerprint"] != prov["fingerprint"]

    run_stage("stats", run, {"source": "navtrain"}, show_progress=False)
    data = json.loads((run / "stats" / "stats.json").read_text())
    assert data["num_points"] == NAVTRAIN_NUM_POINTS and data["mean"] == navtrain_stats().mean.tolist()
    prov = json.loads((run / "stats" / "stats_provenance.json").read_text())
    assert prov["source"] == "navtrain" and prov["fingerprint"] == navtrain_stats().fingerprint()
    again = run_stage("stats", run, {"source": "navtrain"}, show_progress=False)
    assert all(s.get("skipped") for s in again["shards"].values())
