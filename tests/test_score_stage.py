"""The score stage on hand-built ingest + expand shards: human rows, columns, failures, determinism, summary."""

from __future__ import annotations

import copy

import numpy as np
import pyarrow.parquet as pq
import pytest

from export_fixtures import write_upstream
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.runner.manifest import load_manifest
from fte_pipeline.scene.codec import arrow_to_poses
from fte_pipeline.scene.io import scenes_to_table
from fte_pipeline.scoring.api import score_trajectories
from fte_pipeline.scoring.reward import spanning_driving_reward
from fte_pipeline.sources.intent_route import intent_routes, route_label, scene_with_route
from fte_pipeline.runner.stage import RunContext
from fte_pipeline.scoring.stage import METRIC_COLUMNS, SCORES_SCHEMA, ScoreConfig, ScoreStage
from score_stage_fixtures import candidates_table, road_scene, unscoreable_scene
from scoring_fixtures import LANE_WIDTH, straight

A, B, C, D = "a" * 16, "b" * 16, "c" * 16, "d" * 16


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "score"
    scenes = [road_scene(A), road_scene(B, speed=4.0), unscoreable_scene(C)]
    bad = straight(6.0)
    bad[3, 0] = np.nan
    rows = [
        (A, "straight", "intra", 0.5, 0, straight(6.5, lateral=0.3)),
        (A, "left", "inter", 1.0, 0, straight(6.0, lateral=LANE_WIDTH)),  # into the parked car 20 m ahead
        (A, "straight", "intra", 1.0, 1, bad),
        (A, "straight", "intra", 1.0, 2, straight(6.0, lateral=-8.0)),  # leaves the road
        (A, "straight", "intra", 2.0, 0, straight(6.0) * 1e4),  # absurd: 240 km in 4 s
        (C, "straight", "intra", 0.5, 0, straight(6.0)),
        (D, "straight", "intra", 0.5, 0, straight(6.0)),  # no such scene in the shard
    ]
    write_upstream(run_dir, "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table(scenes)})
    write_upstream(run_dir, "expand", {"candidates-00000-of-00001.parquet": candidates_table(rows)})
    manifest = run_stage("score", run_dir, show_progress=False)
    return run_dir, manifest, scenes, rows


def _table(run_dir):
    return pq.read_table(run_dir / "score" / "scores-00000-of-00001.parquet")


def test_rows_columns_and_human_rows(run):
    run_dir, manifest, scenes, rows = run
    assert manifest["status"] == "complete"
    table = _table(run_dir)
    assert table.schema.equals(SCORES_SCHEMA)
    frame = table.to_pandas()
    # scene order, human row first, then the scene's candidates in expand order; C unscoreable, D unknown
    assert frame["token"].tolist() == [A] * 6 + [B]
    assert frame["kind"].tolist() == ["human", "intra", "inter", "intra", "intra", "intra", "human"]
    assert frame.loc[0, "candidate_id"] == f"{A}:human" and frame.loc[0, "intent"] == "straight"
    assert frame.loc[1, "candidate_id"] == f"{A}:straight:0.5:0"
    np.testing.assert_array_equal(arrow_to_poses(table.column("poses"))[0], scenes[0].ego.future_poses)
    human = frame[frame["kind"] == "human"]
    assert (human["pdms"] > 0.8).all() and (human["nc"] == 1).all() and (human["dac"] == 1).all()
    assert (frame.loc[frame["valid"], "ep_reference"] == "pdm_closed").all()


def test_scores_equal_one_direct_call(run):
    run_dir, _, scenes, rows = run
    frame = _table(run_dir).to_pandas()
    poses = np.stack([scenes[0].ego.future_poses] + [r[5] for r in rows[:5]])
    config = ScoreConfig().scorer_config()
    direct = score_trajectories(scenes[0], poses, config=config)
    left = intent_routes(scenes[0])["left"]  # row 2 is an inter-intent "left" sample: scored under its route
    assert left.route is not None and left.lane_change  # the fixture's left neighbour lane
    direct.iloc[2] = score_trajectories(scene_with_route(scenes[0], left), poses[2:3], config=config).iloc[0]
    got = frame[frame["token"] == A].reset_index(drop=True)
    for name in METRIC_COLUMNS[:-1]:
        np.testing.assert_array_equal(got[name].to_numpy(), direct[name].to_numpy(np.float64), err_msg=name)
    np.testing.assert_array_equal(got["sdr"].to_numpy(), spanning_driving_reward(direct))
    assert got["route"].tolist() == ["scene", "scene", route_label(left), "scene", "scene", "scene"]
    assert route_label(left) == " ".join(left.route.lane_ids)
    assert got.loc[2, "nc"] == 0.0 and got.loc[2, "sdr"] == 0.0  # collision with the parked car
    assert got.loc[4, "dac"] == 0.0 and got.loc[4, "sdr"] == 0.0  # off the road


def test_failures_recorded_not_crashing(run):
    run_dir, manifest, _, _ = run
    frame = _table(run_dir).to_pandas()
    for cid, needle in ((f"{A}:straight:1:1", "NaN"), (f"{A}:straight:2:0", "beyond")):
        row = frame[frame["candidate_id"] == cid].iloc[0]
        assert not row["valid"] and needle in row["error"] and row["sdr"] == 0.0 and row["pdms"] == 0.0
    fails = {(f["scene"], f["field"]) for f in manifest["failures"]}
    assert (A, f"poses[{A}:straight:1:1]") in fails and (A, f"poses[{A}:straight:2:0]") in fails
    assert (C, "scene") in fails  # no drivable area / route: reported, not scored as 1
    assert (D, "token") in fails
    assert manifest["num_failures"] == 4


def test_summary_and_determinism(run):
    run_dir, manifest, _, _ = run
    summary = manifest["summary"]
    frame = _table(run_dir).to_pandas()
    assert summary["human_mean"]["pdms"] == pytest.approx(frame.loc[frame["kind"] == "human", "pdms"].mean(), abs=1e-6)
    assert set(summary["human_mean"]) == set(METRIC_COLUMNS)
    assert (summary["scenes"], summary["scored_scenes"], summary["candidates"], summary["invalid_rows"]) == (3, 2, 5, 2)
    cand = frame.loc[frame["kind"] != "human"]
    for m in METRIC_COLUMNS:  # the shards' exact sums give pandas' means over the rows read back
        want = cand[m].mean()
        assert summary["candidate_mean"][m] == (None if np.isnan(want) else pytest.approx(want, abs=1e-6)), m
    # a shard recorded without its sums (an older run being resumed) is read back instead: same summary
    stripped = copy.deepcopy(manifest)
    for entry in stripped["shards"].values():
        del entry["stats"]["metric_sums"]
    context = RunContext(run_dir=run_dir, stage="score")
    assert ScoreStage().finalize(ScoreConfig(), context, stripped)["summary"] == summary
    first = manifest["shards"]["scores-00000-of-00001.parquet"]["sha256"]
    again = run_stage("score", run_dir, force=True, show_progress=False)
    assert again["shards"]["scores-00000-of-00001.parquet"]["sha256"] == first
    assert load_manifest(run_dir / "score")["status"] == "complete"


def test_config_validation():
    with pytest.raises(ValueError, match="sdr_variant"):
        ScoreConfig(sdr_variant="v3")
