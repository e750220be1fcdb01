"""Integration: score (real) -> select -> cot (real, rules backend) -> stats -> export on hand-built scored scenes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow.parquet as pq
import pytest

from export_fixtures import jpeg_bytes, scene_table, straight, write_upstream
from fte_pipeline.export.trajectory_text import TrajectoryStats, rounding_tolerance, text_to_trajectory
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.codec import arrow_to_poses
from fte_pipeline.scene.datatypes import Camera
from score_stage_fixtures import candidates_table, road_scene

datasets = pytest.importorskip("datasets")


def test_pipeline_tail_end_to_end(tmp_path):
    run = tmp_path / "run"
    tokens = ["a1" * 8, "b2" * 8, "c3" * 8]
    scenes = [road_scene(t, speed=s) for t, s in zip(tokens, (5.0, 7.0, 9.0))]
    scenes[0] = dataclasses.replace(scenes[0], camera=Camera("CAM_F0", jpeg_bytes((10, 20, 30)), 32, 24, np.eye(3), np.eye(4)))
    write_upstream(run, "ingest", {"scenes-00000-of-00002.parquet": scene_table(scenes[:2]), "scenes-00001-of-00002.parquet": scene_table(scenes[2:])})
    rows = {0: [], 1: []}
    for shard, scene in zip((0, 0, 1), scenes):
        gt = scene.ego.future_poses
        for k, (scale, lateral) in enumerate([(1.0, 0.2), (1.25, 0.0), (0.8, 0.1), (1.2, -0.6), (0.6, 0.0)]):
            poses = gt.copy()
            poses[:, 0] *= scale
            poses[:, 1] += lateral * np.linspace(0.1, 1.0, 8)
            rows[shard].append((scene.token, "straight", "intra", 1.0, k, poses))
    write_upstream(run, "expand", {f"candidates-0000{i}-of-00002.parquet": candidates_table(rows[i]) for i in (0, 1)})
    for stage, options in (("score", None), ("select", {"min_score": 0.5, "margin": 0.5}), ("cot", None),
                           ("stats", {"trajectories": "gt+expansions"}), ("export", {"test_fraction": 0.34})):
        manifest = run_stage(stage, run, options, show_progress=False)
        assert manifest["status"] == "complete", (stage, manifest)

    selected = {}
    for p in sorted((run / "select").glob("selected-*.parquet")):
        t = pq.read_table(p)
        for cid, keep, pose in zip(t.column("candidate_id").to_pylist(), t.column("selected").to_pylist(), arrow_to_poses(t.column("poses"))):
            if keep:
                selected[cid] = pose
    assert len(selected) > len(tokens)  # some expansions survive
    stats = TrajectoryStats.load(run / "export" / "stats.json")
    sft = datasets.load_dataset("parquet", data_dir=str(run / "export" / "sft"), split="train", cache_dir=str(tmp_path / "hf"))
    assert sorted(sft["candidate_id"]) == sorted(selected)
    for row in sft:
        back = text_to_trajectory(row["conversations"][1]["value"], stats)
        assert np.all(np.abs(back - selected[row["candidate_id"]]) <= rounding_tolerance(stats))
    rl = datasets.load_dataset("parquet", data_dir=str(run / "export" / "rl" / "data"), cache_dir=str(tmp_path / "hf"))
    assert sorted(a["token"] for split in rl.values() for a in split["answer"]) == sorted(tokens)
    card = (run / "export" / "README.md").read_text()
    assert "scenes with a front camera JPEG: 1;" in card and "\"front view\": 2." in card
