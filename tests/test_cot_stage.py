"""The cot stage on ingest output of the bundled sample, with hand-made select shards; the teacher path."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cot_fixtures import braking, ingest_sample, make_scene, straight_poses
from fte_pipeline.cot.answer import validate_answer
from fte_pipeline.cot.rules import derive
from fte_pipeline.cot.stage import OUTPUT_SCHEMA, CotConfig, CotStage
from fte_pipeline.cot.teacher import Teacher, TeacherItem, draw_trajectory, teacher_prompt
from fte_pipeline.scene.trajectory_text import navtrain_stats
from fte_pipeline.runner.stage import RunContext, ShardTask
from fte_pipeline.scene.codec import arrow_to_poses, poses_to_arrow
from fte_pipeline.scene.datatypes import Camera
from fte_pipeline.scene.io import read_scenes
from fte_pipeline.vlm.base import VLMBackend, VLMRequest, VLMResponse

STATS = navtrain_stats()


class ScriptedBackend(VLMBackend):
    """Answers request ``key`` with the next text of ``script[key]`` (the last one repeats); records requests."""

    name = "scripted"

    def __init__(self, script: dict[str, list[str | None]]):
        self.script, self.calls, self.requests = script, {}, []

    @property
    def model(self) -> str:
        return "fake-vlm"

    def generate(self, requests: list[VLMRequest]) -> list[VLMResponse]:
        out = []
        for r in requests:
            self.requests.append(r)
            texts = self.script[r.key]
            n = self.calls.get(r.key, 0)
            self.calls[r.key] = n + 1
            text = texts[min(n, len(texts) - 1)]
            out.append(VLMResponse("", error="server said 500", model=self.model) if text is None else VLMResponse(text, model=self.model))
        return out


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    _, paths = ingest_sample(tmp_path_factory)
    if not paths:
        pytest.skip("no bundled sample")
    run = tmp_path_factory.mktemp("cot-shard")
    scene_path = paths[0]
    scenes = list(read_scenes(scene_path))
    rows, poses = [], []
    for k, s in enumerate(scenes):
        v0 = float(np.linalg.norm(s.ego.velocity))
        for cid, kind, p, sel in (
            (f"{s.token}:human", "human", s.ego.future_poses, True),
            (f"{s.token}:{s.ego.command_name}:0.5:0", "intra", braking(s.ego.future_poses, v0, 2.5) if v0 > 1 else s.ego.future_poses, True),
            (f"{s.token}:{s.ego.command_name}:0.5:1", "intra", s.ego.future_poses * 0.9, k % 2 == 0),
        ):
            rows.append({"token": s.token, "candidate_id": cid, "kind": kind, "intent": s.ego.command_name, "selected": sel,
                         "drop_reason": "" if sel else "near_human", "pdms": 0.97})
            poses.append(p)
    rows.append({"token": "ffffffffffffffff", "candidate_id": "ffffffffffffffff:human", "kind": "human", "intent": "straight",
                 "selected": True, "drop_reason": "", "pdms": 1.0})
    poses.append(scenes[0].ego.future_poses)
    table = pa.table({**{c: [r[c] for r in rows] for c in rows[0]}, "poses": poses_to_arrow(np.array(poses))})
    select_path = run / "selected-00000-of-00001.parquet"
    pq.write_table(table, select_path)
    return run, scene_path, select_path, scenes


def _run(shards, config: CotConfig):
    run, scene_path, select_path, _ = shards
    task = ShardTask(0, 1, {"ingest": [scene_path], "select": [select_path]}, output="cot-00000-of-00001.parquet")
    return CotStage().run_shard(task, config, RunContext(run, "cot", show_progress=False))


def _bytes(table: pa.Table) -> bytes:
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def test_rules_stage_rows_schema_and_determinism(shards):
    _, _, select_path, scenes = shards
    result = _run(shards, CotConfig())
    t = result.table
    assert t.schema == OUTPUT_SCHEMA
    selected = pq.read_table(select_path).filter(pa.compute.field("selected"))
    assert t.num_rows == selected.num_rows - 1  # the row without a scene is a recorded failure
    assert [f.scene for f in result.failures] == ["ffffffffffffffff"] and result.failures[0].field == "token"
    assert set(t.column("kind").to_pylist()) == {"human", "intra"}
    assert t.column("kind").to_pylist().count("human") == len(scenes)
    np.testing.assert_array_equal(arrow_to_poses(t.column("poses")), arrow_to_poses(selected.column("poses"))[: t.num_rows])
    for row in t.to_pylist():
        answer = validate_answer(json.loads(row["answer"]))
        assert row["explanation"] == answer["explanation"] and row["speed"] == answer["meta_behaviour"]["speed"]
        assert json.loads(row["critical_objects"]) == answer["critical_objects"] and row["backend"] == "rules"
    brakes = [r for r in t.to_pylist() if r["candidate_id"].endswith(":0.5:0")]
    assert sum(r["speed"] == "decelerate" for r in brakes) >= len(brakes) - 2
    assert _bytes(_run(shards, CotConfig()).table) == _bytes(t)
    reseeded = _run(shards, CotConfig(wording_seed=7)).table
    assert reseeded.column("explanation").to_pylist() != t.column("explanation").to_pylist()
    assert reseeded.column("command").to_pylist() == t.column("command").to_pylist()


def _valid_teacher_text(scene) -> str:
    answer = derive(scene, scene.ego.future_poses, "straight", "t", STATS).answer
    answer["explanation"] = "The teacher says the ego follows its lane behind the nearby car."
    return json.dumps({k: answer[k] for k in ("critical_objects", "explanation", "meta_behaviour")})


def test_teacher_retries_invalid_then_valid_and_records_errors(shards, monkeypatch):
    _, _, _, scenes = shards
    script = {}
    select = pq.read_table(shards[2]).filter(pa.compute.field("selected"))
    for cid, token in zip(select.column("candidate_id").to_pylist(), select.column("token").to_pylist()):
        scene = next((s for s in scenes if s.token == token), scenes[0])
        if cid.endswith(":human"):
            script[cid] = ["not json at all", '{"critical_objects": {}}', _valid_teacher_text(scene)]
        else:
            script[cid] = [None, _valid_teacher_text(scene)]
    script[f"{scenes[1].token}:human"] = ["still {broken"]  # never valid
    backend = ScriptedBackend(script)
    import fte_pipeline.vlm.base as vlm_base

    monkeypatch.setattr(vlm_base, "shared_backend", lambda name, options: backend)
    result = _run(shards, CotConfig(backend="openai", backend_options={"model": "x"}))
    rows = {r["candidate_id"]: r for r in result.table.to_pylist()}
    human = rows[f"{scenes[0].token}:human"]
    assert human["backend"] == "fake-vlm" and human["attempts"] == 3 and len(human["teacher_errors"]) == 2
    assert "not valid JSON" in human["teacher_errors"][0] and "critical_objects" in human["teacher_errors"][1]
    assert human["explanation"].startswith("The teacher says") and human["future_trajectory"].startswith("[PT, (")
    validate_answer(json.loads(human["answer"]))
    retried = [r for r in backend.requests if r.key == human["candidate_id"]]
    assert "rejected" not in retried[0].prompt and "rejected: answer: not valid JSON" in retried[1].prompt
    intra = next(r for cid, r in rows.items() if cid.endswith(":0.5:0"))
    assert intra["attempts"] == 2 and "backend error" in intra["teacher_errors"][0]
    failed = rows[f"{scenes[1].token}:human"]
    assert failed["backend"] == "rules-fallback" and failed["attempts"] == 3
    teacher_failures = [f for f in result.failures if f.field == "answer"]
    assert len(teacher_failures) == 1 and teacher_failures[0].scene == scenes[1].token and "3 attempts" in teacher_failures[0].error
    assert result.stats["fallbacks"] == 1
    strict = _run(shards, CotConfig(backend="openai", fallback_to_rules=False))
    assert f"{scenes[1].token}:human" not in strict.table.column("candidate_id").to_pylist()


def test_teacher_prompt_and_drawn_image():
    fut = straight_poses(6.0)
    scene = make_scene("0123456789abcdef", 6.0, fut, [])
    image = np.full((240, 320, 3), 90, dtype=np.uint8)
    k = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    # camera 1.5 m above the rear axle looking forward: camera x right = -y ego, y down = -z, z forward = x
    r = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)
    s2e = np.eye(4)
    s2e[:3, :3], s2e[:3, 3] = r, [1.5, 0, 1.5]
    scene.camera = Camera("CAM_F0", cv2.imencode(".jpg", image)[1].tobytes(), 320, 240, k, s2e)
    drawn = cv2.imdecode(np.frombuffer(draw_trajectory(scene.camera, fut), np.uint8), cv2.IMREAD_COLOR)
    assert (drawn[:, :, 1].astype(int) - drawn[:, :, 2]).max() > 80  # a green line appeared
    d = derive(scene, fut, "straight", "0123456789abcdef:human", STATS)
    item = TeacherItem(scene, fut, "straight", "0123456789abcdef:human", d.facts, d.meta)
    text = teacher_prompt(item)
    assert "green line" in text and "t+8: (+" in text and "go straight" in text and "door_opening_vehicle" in text
    req = Teacher(ScriptedBackend({}), max_attempts=2).request(item, 0, None)
    assert len(req.images) == 1 and req.system and req.key == "0123456789abcdef:human"
    braking_scene = make_scene("0123456789abcdee", 6.0, braking(fut, 6.0, 3.0), [])
    assert "no camera image" in teacher_prompt(TeacherItem(braking_scene, fut, "left", "x", d.facts, d.meta))


def test_cot_through_the_runner_on_ingest_output(tmp_path_factory):
    from cot_fixtures import write_select_stage

    from fte_pipeline.runner.executor import run_stage

    run, paths = ingest_sample(tmp_path_factory)
    if not paths:
        pytest.skip("no bundled sample")
    write_select_stage(run, paths)
    manifest = run_stage("cot", run, show_progress=False)
    assert manifest["status"] == "complete" and manifest["num_failures"] == 0
    out = sorted((run / "cot").glob("cot-*.parquet"))
    assert [p.name for p in out] == [p.name.replace("scenes-", "cot-") for p in paths]
    table = pa.concat_tables([pq.read_table(p) for p in out])
    selected = pa.concat_tables([pq.read_table(p) for p in sorted((run / "select").glob("*.parquet"))])
    assert table.num_rows == selected.num_rows == manifest["num_rows"]
    rows = table.to_pylist()
    changes = [r for r in rows if r["candidate_id"].endswith(":left:1:0")]
    assert changes and all(r["command"] == "lane_change_left" for r in changes)
    assert all(r["speed"] == "decelerate" for r in rows if r["candidate_id"].endswith(":0.5:0"))
    again = run_stage("cot", run, show_progress=False)
    assert all(e.get("skipped") for e in again["shards"].values())


def test_teacher_request_on_a_real_camera_frame(tmp_path_factory):
    _, paths = ingest_sample(tmp_path_factory)
    with_camera = [s for p in paths for s in read_scenes(p) if s.camera is not None]
    if not with_camera:
        pytest.skip("no scene with a camera frame in the sample")
    scene = with_camera[0]
    d = derive(scene, scene.ego.future_poses, scene.ego.command_name, f"{scene.token}:human", STATS)
    req = Teacher(ScriptedBackend({}), max_attempts=1).request(TeacherItem(scene, scene.ego.future_poses, scene.ego.command_name, scene.token, d.facts, d.meta), 0, None)
    original = cv2.imdecode(np.frombuffer(scene.camera.jpeg, np.uint8), cv2.IMREAD_COLOR)
    drawn = cv2.imdecode(np.frombuffer(req.images[0], np.uint8), cv2.IMREAD_COLOR)
    assert drawn.shape == original.shape
    diff = np.abs(drawn.astype(int) - original.astype(int)).sum(axis=2) > 60
    assert diff[original.shape[0] // 2 :].sum() > 200  # the drawn path lies on the road, in the lower half


def test_unusable_rows_become_named_failures(shards, tmp_path):
    _, scene_path, _, scenes = shards
    s = scenes[0]
    bad = s.ego.future_poses.copy()
    bad[3, 1] = np.nan
    table = pa.table({
        "token": [s.token, s.token], "candidate_id": [f"{s.token}:human", f"{s.token}:straight:1:9"], "kind": ["human", "intra"],
        "intent": ["straight", "straight"], "selected": [True, True], "poses": poses_to_arrow(np.array([s.ego.future_poses, bad])),
    })
    path = tmp_path / "selected-00000-of-00001.parquet"
    pq.write_table(table, path)
    task = ShardTask(0, 1, {"ingest": [scene_path], "select": [path]}, output="cot-00000-of-00001.parquet")
    result = CotStage().run_shard(task, CotConfig(), RunContext(tmp_path, "cot", show_progress=False))
    assert result.table.column("candidate_id").to_pylist() == [f"{s.token}:human"]
    (failure,) = result.failures
    assert failure.scene == s.token and failure.field == "poses" and f"{s.token}:straight:1:9" in failure.error and str(path) == failure.source
    with pytest.raises(KeyError, match="lacks columns"):
        pq.write_table(table.drop(["intent"]), path)
        CotStage().run_shard(task, CotConfig(), RunContext(tmp_path, "cot", show_progress=False))
