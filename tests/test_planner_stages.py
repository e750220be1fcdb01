"""The train-planner and expand stages through the stage runner (hand-built scenes, tiny sizes)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from planner_fixtures import make_scenes, write_ingest

from fte_pipeline.planner.checkpoint import load_checkpoint
from fte_pipeline.planner.interface import sample_seed
from fte_pipeline.runner.atomic import atomic_write_json, atomic_write_parquet, file_sha256
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.runner.manifest import manifest_path
from fte_pipeline.scene.codec import arrow_to_poses

PLUGIN = {"planner": "planner_fixtures:StraightLinePlanner", "checkpoint": "6.0", "k": 4, "k_inter": 2, "sampler": "ddim"}
TINY_TRAIN = {"epochs": 2, "d_model": 16, "num_heads": 2, "num_layers": 1, "num_agents": 4, "num_lanes": 4, "batch_size": 16,
              "warmup_steps": 2, "train_stride_s": 0.0, "threads": 1}


def _rows(run, stage="expand"):
    return pq.read_table(sorted((run / stage).glob("candidates-*.parquet"))).to_pandas() if stage == "expand" else None


def test_expand_intra_and_inter_from_token_file(tmp_path):
    scenes = make_scenes(6)
    write_ingest(tmp_path / "run", scenes, num_shards=2)
    (tmp_path / "hard.txt").write_text(f"{scenes[0].token}\n{scenes[3].token}\n")
    opts = {**PLUGIN, "noise_scales": [1.0, 2.0], "challenging_tokens_file": str(tmp_path / "hard.txt")}
    m = run_stage("expand", tmp_path / "run", opts, seed=7, show_progress=False)
    assert m["status"] == "complete" and m["num_failures"] == 0
    df = _rows(tmp_path / "run")
    # per scale: 6 scenes x 4 intra + 2 challenging scenes x 3 other intents x 2
    assert len(df) == 2 * (6 * 4 + 2 * 3 * 2) == m["num_rows"]
    assert list(df.columns) == ["token", "candidate_id", "intent", "kind", "noise_scale", "sample_index", "seed", "round", "parent", "poses"]
    assert (df["round"] == 0).all() and (df.parent == "").all()
    assert df.candidate_id.is_unique
    intra = df[df.kind == "intra"]
    own = {s.token: s.ego.command_name for s in scenes}
    assert (intra.intent == intra.token.map(own)).all()
    inter = df[df.kind == "inter"]
    assert set(inter.token) == {scenes[0].token, scenes[3].token}
    assert all(set(g.intent) == {"straight", "left", "right", "unknown"} - {own[t]} for t, g in inter.groupby("token"))
    row = df.iloc[5]
    assert row.candidate_id == f"{row.token}:{row.intent}:{row.noise_scale:g}:{row.sample_index}"
    assert row.seed == sample_seed(7, row.token, row.intent, row.noise_scale, row.sample_index)
    poses = arrow_to_poses(pq.read_table(sorted((tmp_path / "run" / "expand").glob("*.parquet"))[0]).column("poses"))
    assert poses.shape[1:] == (8, 3) and poses[0, -1, 0] == pytest.approx(24.0)


def test_expand_uses_filter_shards_and_is_deterministic_and_resumable(tmp_path):
    scenes = make_scenes(4)
    for run in ("a", "b"):
        paths = write_ingest(tmp_path / run, scenes, num_shards=2)
        shards = {}
        for i, p in enumerate(paths):
            tokens = pq.read_table(p, columns=["token"]).column("token").to_pylist()
            import pyarrow as pa

            name = f"filter-{i:05d}-of-00002.parquet"
            atomic_write_parquet(tmp_path / run / "filter" / name, pa.table({"token": tokens, "challenging": [i == 1] * len(tokens)}))
            shards[name] = {"index": i, "status": "done"}
        atomic_write_json(manifest_path(tmp_path / run / "filter"), {"stage": "filter", "status": "complete", "shards": shards})
        run_stage("expand", tmp_path / run, PLUGIN, show_progress=False)
    a, b = (sorted((tmp_path / r / "expand").glob("*.parquet")) for r in ("a", "b"))
    assert [file_sha256(p) for p in a] == [file_sha256(p) for p in b]
    df = _rows(tmp_path / "a")
    assert set(df[df.kind == "inter"].token) == {s.token for s in scenes[1::2]}
    again = run_stage("expand", tmp_path / "a", PLUGIN, show_progress=False)
    assert all(s.get("skipped") for s in again["shards"].values())


def test_expand_records_bad_scene_and_keeps_the_rest(tmp_path):
    scenes = make_scenes(4)
    scenes[2].ego.history_velocities[-1, 0] = np.nan
    write_ingest(tmp_path / "run", scenes, num_shards=1)
    m = run_stage("expand", tmp_path / "run", PLUGIN, show_progress=False)
    assert m["status"] == "complete" and m["num_failures"] == 1
    assert m["failures"][0]["scene"] == scenes[2].token and "bad velocity" in m["failures"][0]["error"]
    assert set(_rows(tmp_path / "run").token) == {s.token for i, s in enumerate(scenes) if i != 2}


def test_expand_needs_a_checkpoint(tmp_path):
    write_ingest(tmp_path / "run", make_scenes(2), num_shards=1)
    with pytest.raises(FileNotFoundError, match="train-planner"):
        run_stage("expand", tmp_path / "run", {"k": 2}, show_progress=False)


def test_train_planner_stage_then_expand_with_its_checkpoint(tmp_path):
    scenes = make_scenes(12)
    scenes[5].ego.future_poses[3, 0] = np.nan
    write_ingest(tmp_path / "run", scenes, num_shards=2)
    m = run_stage("train-planner", tmp_path / "run", TINY_TRAIN, seed=3, show_progress=False)
    assert m["status"] == "complete", m
    assert m["num_failures"] == 1 and m["failures"][0]["field"] == "ego.future_poses"
    stage_dir = tmp_path / "run" / "train-planner"
    assert (stage_dir / "loss_curve.png").read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((stage_dir / "training.json").read_text())
    assert summary["val_logs"] and not set(summary["val_logs"]) & set(summary["train_logs"])
    assert summary["num_train_examples"] == 2 * sum(1 for i, s in enumerate(scenes) if s.log_id in summary["train_logs"] and i != 5)
    assert len(summary["train_loss"]) == 2 and np.isfinite(summary["val_loss"]).all()
    model, norm, meta = load_checkpoint(stage_dir / "planner.pt")
    assert model.model_cfg.d_model == 16 and meta["val_logs"] == summary["val_logs"]
    first = (stage_dir / "planner.pt").read_bytes()
    m2 = run_stage("train-planner", tmp_path / "run", TINY_TRAIN, seed=3, force=True, show_progress=False)
    assert m2["status"] == "complete" and (stage_dir / "planner.pt").read_bytes() == first  # deterministic training
    e = run_stage("expand", tmp_path / "run", {"k": 3, "num_steps": 2, "noise_scales": [0.0, 1.0], "sampler": "ddim"}, show_progress=False)
    assert e["status"] == "complete" and e["num_rows"] == 2 * 3 * len(scenes)
    df = _rows(tmp_path / "run")
    zero = df[df.noise_scale == 0.0]
    assert all(len({tuple(p) for p in g.poses}) == 1 for _, g in zero.groupby("token"))
    assert torch.isfinite(torch.tensor(np.stack(df.poses.to_numpy()))).all()


SAMPLE_AV2 = Path(__file__).resolve().parents[1] / "data" / "sample" / "av2"


@pytest.mark.skipif(not SAMPLE_AV2.is_dir(), reason="bundled sample data/sample/av2 missing")
def test_train_planner_recuts_finer_windows_from_the_ingest_sources(tmp_path):
    run = tmp_path / "run"
    ingest = run_stage("ingest", run, {"sources": [{"type": "av2", "root": str(SAMPLE_AV2)}], "camera_windows": False}, show_progress=False)
    assert ingest["status"] == "complete"
    opts = {**TINY_TRAIN, "epochs": 1, "train_stride_s": 0.1, "val_fraction": 0.0, "mirror": False}
    m = run_stage("train-planner", run, opts, show_progress=False)
    assert m["status"] == "complete", m
    fine = run_stage("ingest", run / "train-planner" / "windows", show_progress=False, options={**ingest["config"], "stride_s": 0.1})
    assert all(s.get("skipped") for s in fine["shards"].values())  # the stage's own re-cut, reused
    summary = json.loads((run / "train-planner" / "training.json").read_text())
    assert summary["num_train_examples"] == fine["num_rows"] >= 4 * ingest["num_rows"]
