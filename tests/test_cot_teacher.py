"""The teacher path through the real transformers backend (a tiny random Qwen2.5-VL): its random text never
validates, so every sample is retried, recorded as a failure and written with the rules fallback."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cot_fixtures import ingest_sample
from fte_pipeline.cot.answer import validate_answer
from fte_pipeline.cot.stage import CotConfig, CotStage
from fte_pipeline.runner.stage import RunContext, ShardTask
from fte_pipeline.scene.codec import poses_to_arrow
from fte_pipeline.scene.io import read_scenes


def test_tiny_vlm_teacher_failures_are_retried_recorded_and_fall_back(tmp_path_factory):
    pytest.importorskip("transformers")
    from fte_pipeline.vlm.tiny import build_tiny_qwen2_5_vl

    _, paths = ingest_sample(tmp_path_factory)
    if not paths:
        pytest.skip("no bundled sample")
    work = tmp_path_factory.mktemp("cot-tiny")
    checkpoint = build_tiny_qwen2_5_vl(work / "tiny")
    scene_path = next(p for p in paths if any(s.camera is not None for s in read_scenes(p)))
    scenes = [s for s in read_scenes(scene_path)]
    picked = [s for s in scenes if s.camera is not None][:1] + [s for s in scenes if s.camera is None][:1]
    table = pa.table({
        "token": [s.token for s in picked], "candidate_id": [f"{s.token}:human" for s in picked], "kind": ["human"] * len(picked),
        "intent": [s.ego.command_name for s in picked], "selected": [True] * len(picked),
        "poses": poses_to_arrow(np.array([s.ego.future_poses for s in picked])),
    })
    select_path = work / "selected-00000-of-00001.parquet"
    pq.write_table(table, select_path)
    config = CotConfig(backend="transformers", backend_options={"model": str(checkpoint), "device": "cpu", "batch_size": 4},
                       max_attempts=2, max_tokens=12)
    task = ShardTask(0, 1, {"ingest": [scene_path], "select": [select_path]}, output="cot-00000-of-00001.parquet")
    result = CotStage().run_shard(task, config, RunContext(work, "cot", show_progress=False))
    rows = result.table.to_pylist()
    assert len(rows) == len(picked) and result.stats["fallbacks"] == len(picked)
    for row in rows:
        assert row["backend"] == "rules-fallback" and row["attempts"] == 2 and len(row["teacher_errors"]) == 2
        assert all("answer:" in e or "backend error" in e for e in row["teacher_errors"])
        validate_answer(json.loads(row["answer"]))
    assert sorted(f.scene for f in result.failures) == sorted(s.token for s in picked)
    assert all(f.field == "answer" and "2 attempts" in f.error for f in result.failures)
