"""A log whose every scene fails leaves an empty shard; every stage takes it (and a run with no rows at all).

Before: ``select`` raised IndexError on a zero-row score shard, which blocked cot, stats and export; ``stats``
refused to write anything for zero trajectories. The planner is the test plug-in (no training needed).
"""

from __future__ import annotations

import json
import pickle

import pyarrow.parquet as pq
import pytest

from fte_pipeline.runner.executor import run_stage
from scenarionet_fixtures import sample_scenario, truncated

STAGES = ("ingest", "filter", "expand", "score", "select", "cot", "stats", "export")
PLUGIN = {"planner": "planner_fixtures:StraightLinePlanner", "checkpoint": "6.0", "k": 4, "k_inter": 2, "sampler": "ddim"}


def _run(tmp_path, logs: dict[str, bytes]) -> tuple:
    root = tmp_path / "logs"
    root.mkdir()
    for name, data in logs.items():
        (root / name).write_bytes(data)
    options = {"ingest": {"sources": [{"type": "scenarionet", "root": str(root)}]}, "expand": PLUGIN,
               "stats": {"allow_few_points": True}}
    run = tmp_path / "run"
    return run, {name: run_stage(name, run, options.get(name), show_progress=False) for name in STAGES}


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    good = pickle.dumps(truncated(sample_scenario(), 75))  # 7.5 s of scene-1077: two windows
    return _run(tmp_path_factory.mktemp("mixed"), {"a_broken.pkl": b"not a pickle", "b_good.pkl": good})


def test_every_stage_carries_on_past_an_empty_shard(mixed):
    run, manifests = mixed
    for name, manifest in manifests.items():
        assert manifest["status"] == "complete", (name, manifest["shards"])
    assert manifests["ingest"]["failures"][0]["source"].endswith("a_broken.pkl")
    for name in ("ingest", "filter", "expand", "score", "select", "cot"):
        rows = [e["rows"] for e in sorted(manifests[name]["shards"].values(), key=lambda e: e["index"])]
        assert rows[0] == 0 and rows[1] > 0, (name, rows)
    scenes = manifests["ingest"]["num_rows"]
    assert scenes == 2
    rl = sum(pq.read_metadata(p).num_rows for p in (run / "export" / "rl" / "data").rglob("*.parquet"))
    assert rl == scenes


def test_a_run_with_no_rows_at_all_completes(tmp_path):
    run, manifests = _run(tmp_path, {"broken.pkl": b"\x80\x04truncated"})
    for name, manifest in manifests.items():
        assert manifest["status"] == "complete", (name, manifest["shards"])
        assert manifest["num_rows"] == 0 or name == "stats", name
    # no trajectories to compute statistics from: the released ones are written, and the manifest says so
    (failure,) = manifests["stats"]["failures"]
    assert "navtrain" in failure["error"]
    assert json.loads((run / "stats" / "stats_provenance.json").read_text())["source"] == "navtrain"
    assert set(json.loads((run / "stats" / "stats.json").read_text())) >= {"mean", "std"}
    assert not list((run / "export" / "sft").glob("*.parquet"))


def test_train_planner_trains_past_an_empty_scene_shard(mixed):
    run, _ = mixed
    tiny = {"epochs": 1, "train_stride_s": 0.5, "d_model": 32, "num_layers": 1}
    manifest = run_stage("train-planner", run, tiny, show_progress=False)
    assert manifest["status"] == "complete" and (run / "train-planner" / "planner.pt").stat().st_size > 0
