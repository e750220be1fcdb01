"""The filter stage through the runner: heuristic default, the tiny transformers model (unparseable answers
become failures, never guesses), and the openai backend with the paper's prompt, retries and the cache."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
from export_fixtures import write_upstream
from test_filter_heuristic import road_scene
from test_vlm_openai import LoopbackServer, request_from_messages

from fte_pipeline.filter.parse import parse_answer
from fte_pipeline.filter.prompt import EXAMPLE_1, EXAMPLE_2, QUESTION
from fte_pipeline.filter.stage import FILTER_SCHEMA
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.io import scenes_to_table

TOKENS = ["a000000000000001", "a000000000000002", "a000000000000003", "a000000000000004"]


@pytest.fixture
def run_dir(tmp_path):
    shard0 = [road_scene(TOKENS[0], num_lanes=1), road_scene(TOKENS[1], num_lanes=2)]
    shard1 = [road_scene(TOKENS[2], num_lanes=1, branch_at=20.0, with_camera=True), road_scene(TOKENS[3], num_lanes=1, speed=0.0, agents=[(20.0, 0.0, "vehicle")])]
    write_upstream(tmp_path, "ingest", {
        "scenes-00000-of-00002.parquet": scenes_to_table(shard0),
        "scenes-00001-of-00002.parquet": scenes_to_table(shard1),
    })
    return tmp_path


def _rows(run_dir) -> list[dict]:
    files = sorted((run_dir / "filter").glob("filter-*.parquet"))
    assert [f.name for f in files] == ["filter-00000-of-00002.parquet", "filter-00001-of-00002.parquet"]
    tables = [pq.read_table(f) for f in files]
    assert all(t.schema.remove_metadata() == FILTER_SCHEMA for t in tables)
    return [r for t in tables for r in t.to_pylist()]


def test_heuristic_default_flags_and_is_deterministic(run_dir):
    manifest = run_stage("filter", run_dir, show_progress=False)
    assert manifest["status"] == "complete" and manifest["num_failures"] == 0
    rows = _rows(run_dir)
    assert [r["token"] for r in rows] == TOKENS
    assert [r["challenging"] for r in rows] == [False, True, True, False]
    assert rows[1]["intents"] == ["straight", "right"] and rows[2]["intents"] == ["left", "straight", "right"]
    assert {r["backend"] for r in rows} == {"heuristic"} and {r["view"] for r in rows} == {"bev"}
    for r in rows:
        parsed = parse_answer(r["raw_response"])
        assert parsed.summary == r["summary"] and r["non_lane_keeping_intent"] == ("Yes" if r["challenging"] else "No")
    summary = manifest["filter_summary"]
    assert summary["flagged"] == 2 and summary["flagged_fraction"] == 0.5 and summary["parsed"] == 4
    before = [p.read_bytes() for p in sorted((run_dir / "filter").glob("*.parquet"))]
    run_stage("filter", run_dir, force=True, show_progress=False)
    assert [p.read_bytes() for p in sorted((run_dir / "filter").glob("*.parquet"))] == before


def test_tiny_transformers_model_gibberish_is_recorded_as_failures(run_dir, tiny_checkpoint):
    options = {"backend": "transformers", "model": str(tiny_checkpoint), "max_tokens": 8, "parse_retries": 1}
    manifest = run_stage("filter", run_dir, options, show_progress=False)
    rows = _rows(run_dir)
    assert [r["challenging"] for r in rows] == [None] * 4 and all(r["intents"] == [] for r in rows)
    assert [r["view"] for r in rows] == ["bev", "bev", "camera", "bev"]
    assert {r["backend"] for r in rows} == {f"transformers:{tiny_checkpoint.name}"}
    assert all(r["raw_response"] for r in rows)
    failures = manifest["failures"]
    assert [f["scene"] for f in failures] == TOKENS and {f["field"] for f in failures} == {"raw_response"}
    assert all("after 2 attempt(s)" in f["error"] and "last raw response" in f["error"] for f in failures)
    assert manifest["filter_summary"]["parsed"] == 0 and manifest["filter_summary"]["flagged_fraction"] is None
    assert (run_dir / "filter" / "vlm_cache").is_dir()


def test_openai_backend_sends_the_papers_prompt_and_retries_unparseable_answers(run_dir):
    def answer(req, body):
        if body["temperature"] == 0.0 and req.images[0].startswith(b"\x89PNG"):
            return "I am not sure what to say."  # BEV scenes: first answer unparseable, the re-ask parses
        return EXAMPLE_2 if req.images[0].startswith(b"\xff\xd8") else EXAMPLE_1

    with LoopbackServer(answer) as server:
        options = {"backend": "openai", "model": "Qwen/Qwen2.5-VL-72B-Instruct", "base_url": server.base_url}
        manifest = run_stage("filter", run_dir, options, show_progress=False)
        assert manifest["num_failures"] == 0
        rows = _rows(run_dir)
        assert [r["challenging"] for r in rows] == [False, False, True, False]
        assert [r["view"] for r in rows] == ["bev", "bev", "camera", "bev"]
        assert rows[2]["intents"] == ["left", "straight", "right"] and rows[2]["raw_response"] == EXAMPLE_2
        assert len(server.bodies) == 4 + 3  # three BEV scenes were asked twice
        retry = [b for b in server.bodies if b["temperature"] > 0]
        assert len(retry) == 3 and all(isinstance(b["seed"], int) for b in retry)
        req = request_from_messages(server.bodies[0])
        assert req.prompt == QUESTION and req.few_shot == [(QUESTION, EXAMPLE_1), (QUESTION, EXAMPLE_2)]
        assert len(req.images) == 1 and req.system is None
        sent = len(server.bodies)
        run_stage("filter", run_dir, options, force=True, show_progress=False)
        assert len(server.bodies) == sent  # everything came from the cache in the run folder
        assert _rows(run_dir) == rows


def test_camera_view_without_a_camera_is_a_failure_not_a_crash(run_dir):
    with LoopbackServer(lambda req, body: EXAMPLE_1) as server:
        options = {"backend": "openai", "model": "m", "base_url": server.base_url, "view": "camera", "cache_dir": "none"}
        manifest = run_stage("filter", run_dir, options, show_progress=False)
    assert [r["token"] for r in _rows(run_dir)] == [TOKENS[2]]
    assert [(f["scene"], f["field"]) for f in manifest["failures"]] == [(t, "camera") for t in (TOKENS[0], TOKENS[1], TOKENS[3])]


def test_bad_scene_is_a_failure_naming_the_field_and_the_rest_of_the_shard_goes_on(tmp_path):
    bad = road_scene(TOKENS[1], num_lanes=2)
    bad.map.lane_left_neighbors[1] = 9
    write_upstream(tmp_path, "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(TOKENS[0], num_lanes=1), bad])})
    manifest = run_stage("filter", tmp_path, show_progress=False)
    rows = pq.read_table(tmp_path / "filter" / "filter-00000-of-00001.parquet").to_pylist()
    assert [r["challenging"] for r in rows] == [False, None]
    (failure,) = manifest["failures"]
    assert failure["scene"] == TOKENS[1] and failure["field"] == "backend"
    assert "map.lane_left_neighbors" in failure["error"] and "after 1 attempt(s)" in failure["error"]


SAMPLE_AV2 = Path(__file__).resolve().parents[1] / "data" / "sample" / "av2"


@pytest.mark.skipif(not SAMPLE_AV2.is_dir(), reason="bundled sample data/sample/av2 not present")
def test_real_sample_scenes_all_parse_and_render(tmp_path):
    from fte_pipeline.filter.bev_view import bev_png
    from fte_pipeline.filter.front_view import front_png
    from fte_pipeline.scene.io import read_scenes

    ingest = run_stage("ingest", tmp_path, {"sources": [{"type": "av2", "root": str(SAMPLE_AV2)}]}, show_progress=False)
    manifest = run_stage("filter", tmp_path, show_progress=False)
    rows = [r for p in sorted((tmp_path / "filter").glob("filter-*.parquet")) for r in pq.read_table(p).to_pylist()]
    assert manifest["num_failures"] == 0 and len(rows) == ingest["num_rows"] > 0
    assert all(r["challenging"] is not None and r["intents"] and r["summary"] for r in rows)
    scene = next(read_scenes(sorted((tmp_path / "ingest").glob("scenes-*.parquet"))[0]))
    assert len(bev_png(scene)) < 200_000 and len(front_png(scene)) < 200_000
