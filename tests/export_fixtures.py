"""Small hand-built upstream shards (documented schemas) for the select / stats / export tests."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from fte_pipeline.runner.manifest import MANIFEST_NAME
from fte_pipeline.scene.codec import poses_to_arrow
from fte_pipeline.scene.datatypes import (
    EGO_FUTURE_TIMES,
    Agents,
    Camera,
    EgoState,
    MapData,
    Ragged,
    Route,
    Scene,
)
from fte_pipeline.scene.io import scenes_to_table


def straight(speed: float, lateral: float = 0.0, heading: float = 0.0) -> np.ndarray:
    """(8, 3) a constant-speed trajectory with a lateral offset growing linearly to ``lateral`` at 4 s."""
    t = EGO_FUTURE_TIMES
    return np.stack([speed * t, lateral * t / t[-1], np.full_like(t, heading)], axis=-1)


def write_upstream(run_dir: Path, stage: str, files: dict[str, pa.Table | bytes | str], kind: str = "map") -> list[Path]:
    """Writes files of a finished upstream stage plus a complete ``_manifest.json`` listing them in order."""
    stage_dir = run_dir / stage
    stage_dir.mkdir(parents=True, exist_ok=True)
    shards = {}
    for i, (name, content) in enumerate(files.items()):
        path = stage_dir / name
        if isinstance(content, pa.Table):
            pq.write_table(content, path)
        elif isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
        entry = {"index": i, "status": "done", "rows": 1}
        if kind == "reduce":
            entry["artifacts"] = [name]
        shards[name if kind == "map" else f"task-{i:05d}"] = entry
    manifest = {"stage": stage, "kind": kind, "status": "complete", "shards": shards, "num_rows": len(files)}
    (stage_dir / MANIFEST_NAME).write_text(json.dumps(manifest))
    return [stage_dir / n for n in files]


def score_table(rows: list[dict]) -> pa.Table:
    """A score-stage table from dicts with token, candidate_id, kind, poses (8, 3), pdms (+ optional epdms)."""
    poses = np.stack([r["poses"] for r in rows]) if rows else np.zeros((0, 8, 3))
    return pa.table(
        {
            "token": pa.array([r["token"] for r in rows], pa.string()),
            "candidate_id": pa.array([r["candidate_id"] for r in rows], pa.string()),
            "intent": pa.array([r.get("intent", "straight") for r in rows], pa.string()),
            "kind": pa.array([r["kind"] for r in rows], pa.string()),
            "poses": poses_to_arrow(poses),
            "pdms": pa.array([float(r["pdms"]) for r in rows], pa.float64()),
            "epdms": pa.array([float(r.get("epdms", r["pdms"])) for r in rows], pa.float64()),
        }
    )


def jpeg_bytes(color: tuple[int, int, int], size: tuple[int, int] = (32, 24)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", size, color).save(buf, format="JPEG")
    return buf.getvalue()


def _empty_map() -> MapData:
    e2, ei = Ragged.empty((2,)), Ragged.empty((), np.int64)
    no = np.zeros(0, dtype=object)
    return MapData(
        lane_ids=no, lane_centerlines=e2, lane_polygons=e2, lane_is_intersection=np.zeros(0, bool), lane_types=no,
        lane_left_marks=no, lane_right_marks=no, lane_successors=ei, lane_predecessors=ei,
        lane_left_neighbors=np.zeros(0, np.int64), lane_right_neighbors=np.zeros(0, np.int64), area_ids=no,
        area_layers=np.zeros(0, np.int8), area_polygons=e2, area_holes=e2, area_hole_owner=np.zeros(0, np.int64),
    )


def make_scene(token: str, speed: float = 5.0, command: int = 1, with_camera: bool = True) -> Scene:
    """A minimal canonical scene: straight history at ``speed`` m/s, GT future, optional 32x24 camera JPEG."""
    history = np.stack([np.array([-1.5, -1.0, -0.5, 0.0]) * speed, np.array([0.05, 0.0, 0.0, 0.0]), np.zeros(4)], -1)
    onehot = np.zeros(4, np.int8)
    onehot[command] = 1
    ego = EgoState(
        history_poses=history, history_velocities=np.tile([speed, 0.0], (4, 1)), history_accelerations=np.zeros((4, 2)),
        future_poses=straight(speed), size=np.array([4.9, 2.0, 1.8]), command=onehot, command_source="log",
        global_pose=np.zeros(3),
    )
    camera = None
    if with_camera:
        camera = Camera("CAM_F0", jpeg_bytes((int(speed * 20) % 256, 80, 160)), 32, 24, np.eye(3), np.eye(4))
    return Scene(
        token=token, log_id="log-" + token, source="navsim", map_location="test-city", timestamp_us=1_000_000,
        license="CC BY-NC-SA 4.0", ego=ego, agents=Agents.empty(), map=_empty_map(),
        route=Route(np.zeros(0, dtype=object), np.zeros((0, 3)), "gt_future"), camera=camera,
    )


def scene_table(scenes: list[Scene]) -> pa.Table:
    return scenes_to_table(scenes)


def answer_json(trajectory_text: str, explanation: str = "The road ahead is clear, so the expert keeps its lane.") -> str:
    """A released-style strict JSON answer (default ``json.dumps`` separators, released key order)."""
    from fte_pipeline.cot.prompt import CRITICAL_OBJECT_CLASSES

    return json.dumps(
        {
            "critical_objects": {name: "no" for name in CRITICAL_OBJECT_CLASSES},
            "explanation": explanation,
            "meta_behaviour": {"speed": "keep", "command": "lane_follow"},
            "future_trajectory": trajectory_text,
        }
    )


def cot_table(rows: list[dict]) -> pa.Table:
    """A cot-stage table from dicts with token, candidate_id, kind, poses, answer (+ backend)."""
    poses = np.stack([r["poses"] for r in rows]) if rows else np.zeros((0, 8, 3))
    return pa.table(
        {
            "token": pa.array([r["token"] for r in rows], pa.string()),
            "candidate_id": pa.array([r["candidate_id"] for r in rows], pa.string()),
            "kind": pa.array([r["kind"] for r in rows], pa.string()),
            "poses": poses_to_arrow(poses),
            "answer": pa.array([r["answer"] for r in rows], pa.string()),
            "backend": pa.array([r.get("backend", "template") for r in rows], pa.string()),
        }
    )
