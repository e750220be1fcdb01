"""The whole pipeline on the NAVSIM fixtures: ingest -> ... -> export, the RL rows keyed by the NAVSIM scene tokens."""

from __future__ import annotations

import pyarrow.parquet as pq

from fte_pipeline.runner.executor import run_stage
from fte_pipeline.runner.registry import STAGES
from fte_pipeline.scene.io import read_scenes

from fte_pipeline.sources.navsim_log import read_log

SMALL = {
    "train-planner": {"epochs": 1, "d_model": 32, "num_layers": 1},
    "expand": {"k": 4, "k_inter": 2, "noise_scales": [1.0]},
    "stats": {"source": "navtrain"},  # the fixture's few GT futures are below the stats stage's min_points
}


def test_navsim_fixture_through_every_stage(navsim_fixture, tmp_path):
    fixture = navsim_fixture
    scene_filter = tmp_path / "every4.yaml"
    scene_filter.write_text("num_history_frames: 4\nnum_future_frames: 10\nframe_interval: 4\nhas_route: true\n")
    run = tmp_path / "run"
    ingest = {"sources": [f"navsim:{fixture.log_dir}"], "navsim_maps_root": str(fixture.maps_root), "navsim_scene_filter": str(scene_filter)}
    manifests = {name: run_stage(name, run, ingest if name == "ingest" else SMALL.get(name), show_progress=False) for name in STAGES}
    assert all(m["status"] == "complete" for m in manifests.values()), {n: m["status"] for n, m in manifests.items()}
    # NAVSIM's tokens: the current frame (index 3) of every 4th window start
    expected = []
    for log in fixture.logs:
        frames = read_log(log)
        expected += [frames[i + 3]["token"] for i in range(0, len(frames) - 13, 4)]
    scenes = [s for p in sorted((run / "ingest").glob("scenes-*.parquet")) for s in read_scenes(p)]
    assert [s.token for s in scenes] == expected and {s.source for s in scenes} == {"navsim"}
    score = manifests["score"]["summary"]
    assert score["scored_scenes"] == len(expected) and score["human_mean"]["dac"] == 1.0
    rl = [row for p in sorted((run / "export" / "rl" / "data").glob("*.parquet")) for row in pq.read_table(p).to_pylist()]
    assert sorted(r["answer"]["token"] for r in rl) == sorted(expected)
