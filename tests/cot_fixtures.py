"""Hand-built scenes for the cot tests: a straight two-lane road (ego lane y = 0, left lane y = 3.5 m)."""

from __future__ import annotations

import numpy as np

from fte_pipeline.scene.datatypes import (
    AGENT_TIMES,
    EGO_FUTURE_TIMES,
    Agents,
    EgoState,
    MapData,
    MapLayer,
    Ragged,
    Route,
    Scene,
    TrafficLights,
)

LANE_WIDTH = 3.5


def straight_poses(speed: float, accel: float = 0.0, lateral: float = 0.0) -> np.ndarray:
    """(8, 3) poses at constant acceleration along x (stopping at v = 0), shifted smoothly by ``lateral`` metres."""
    t = EGO_FUTURE_TIMES
    t_stop = -speed / accel if accel < 0 else np.inf
    tt = np.minimum(t, t_stop)
    x = speed * tt + 0.5 * accel * tt**2
    blend = 0.5 - 0.5 * np.cos(np.pi * np.clip(t / 3.0, 0, 1))
    y = lateral * blend
    h = np.arctan2(np.gradient(y, x) if np.all(np.diff(x) > 0) else np.zeros_like(y), 1.0)
    return np.stack([x, y, h], axis=-1)


def two_lane_map(crosswalk_x: float | None = None) -> MapData:
    xs = np.linspace(-60, 120, 37)
    center = [np.stack([xs, np.full_like(xs, y)], -1) for y in (0.0, LANE_WIDTH)]
    polys = [np.array([[-60, y - 1.75], [120, y - 1.75], [120, y + 1.75], [-60, y + 1.75]]) for y in (0.0, LANE_WIDTH)]
    areas = [np.array([[-60, -1.75], [120, -1.75], [120, 5.25], [-60, 5.25]])]
    layers = [int(MapLayer.ROADBLOCK)]
    if crosswalk_x is not None:
        areas.append(np.array([[crosswalk_x, -6], [crosswalk_x + 4, -6], [crosswalk_x + 4, 9], [crosswalk_x, 9]]))
        layers.append(int(MapLayer.CROSSWALK))
    return MapData(
        lane_ids=np.array(["ego_lane", "left_lane"], dtype=object),
        lane_centerlines=Ragged.from_list(center),
        lane_polygons=Ragged.from_list(polys),
        lane_is_intersection=np.zeros(2, dtype=bool),
        lane_types=np.array(["VEHICLE", "VEHICLE"], dtype=object),
        lane_left_marks=np.array(["DASHED_WHITE", "SOLID_YELLOW"], dtype=object),
        lane_right_marks=np.array(["SOLID_WHITE", "DASHED_WHITE"], dtype=object),
        lane_successors=Ragged.from_list([[], []], item_shape=(), dtype=np.int64),
        lane_predecessors=Ragged.from_list([[], []], item_shape=(), dtype=np.int64),
        lane_left_neighbors=np.array([1, -1], dtype=np.int64),
        lane_right_neighbors=np.array([-1, 0], dtype=np.int64),
        area_ids=np.array([f"area{i}" for i in range(len(areas))], dtype=object),
        area_layers=np.array(layers, dtype=np.int8),
        area_polygons=Ragged.from_list(areas),
        area_holes=Ragged.empty(),
        area_hole_owner=np.zeros(0, dtype=np.int64),
    )


def agent(kind: str, start: tuple[float, float], velocity: tuple[float, float], size: tuple[float, float, float], heading: float | None = None) -> dict:
    """One agent moving at constant velocity over ``AGENT_TIMES`` (position ``start`` at t0)."""
    v = np.asarray(velocity, dtype=np.float64)
    xy = np.asarray(start, dtype=np.float64) + AGENT_TIMES[:, None] * v
    h = np.full(len(AGENT_TIMES), np.arctan2(v[1], v[0]) if heading is None and np.linalg.norm(v) > 0 else (heading or 0.0))
    return {"type": kind, "poses": np.column_stack([xy, h]), "vel": np.tile(v, (len(AGENT_TIMES), 1)), "size": size}


def make_scene(token: str, ego_speed: float, future: np.ndarray, agents: list[dict], crosswalk_x: float | None = None, lights: TrafficLights | None = None) -> Scene:
    n = len(agents)
    ag = Agents(
        ids=np.array([f"{token}-a{i}" for i in range(n)], dtype=object),
        types=np.array([a["type"] for a in agents], dtype=object),
        sizes=np.array([a["size"] for a in agents], dtype=np.float64).reshape(n, 3),
        poses=np.array([a["poses"] for a in agents]).reshape(n, len(AGENT_TIMES), 3),
        velocities=np.array([a["vel"] for a in agents]).reshape(n, len(AGENT_TIMES), 2),
        valid=np.ones((n, len(AGENT_TIMES)), dtype=bool),
    ) if n else Agents.empty()
    hist_t = np.array([-1.5, -1.0, -0.5, 0.0])
    ego = EgoState(
        history_poses=np.column_stack([hist_t * ego_speed, np.zeros(4), np.zeros(4)]),
        history_velocities=np.column_stack([np.full(4, ego_speed), np.zeros(4)]),
        history_accelerations=np.zeros((4, 2)),
        future_poses=np.asarray(future, dtype=np.float64),
        size=np.array([4.9, 2.0, 1.6]),
        command=np.array([0, 1, 0, 0], dtype=np.int8),
        command_source="route",
        global_pose=np.zeros(3),
    )
    xs = np.linspace(0, 100, 51)
    route = Route(np.array(["ego_lane"], dtype=object), np.column_stack([xs, np.zeros_like(xs), np.zeros_like(xs)]), "map")
    return Scene(token, "log-" + token, "handmade", "nowhere", 0, "test", ego, ag, two_lane_map(crosswalk_x), route, lights or TrafficLights.empty())


_INGESTED: dict[str, list] = {}


def ingest_sample(tmp_path_factory) -> tuple:
    """(run dir, scene shard paths) of one ``ingest`` run over the bundled sample (data/sample), shared by every
    cot test of the session; (None, []) without the sample."""
    from pathlib import Path

    from fte_pipeline.runner.executor import run_stage

    if not (Path(__file__).resolve().parents[1] / "data" / "sample" / "av2").is_dir():
        return None, []
    if "run" not in _INGESTED:
        run = tmp_path_factory.mktemp("cot-ingest")
        manifest = run_stage("ingest", run, show_progress=False)
        assert manifest["status"] == "complete", manifest
        _INGESTED["run"] = [run, sorted((Path(run) / "ingest").glob("scenes-*.parquet"))]
    run, paths = _INGESTED["run"]
    return run, list(paths)


def sample_scenes(tmp_path_factory) -> list[Scene]:
    """The real scenes of the bundled sample (AV2 and nuScenes), through the ingest stage; [] without it."""
    from fte_pipeline.scene.io import read_scenes

    return [scene for path in ingest_sample(tmp_path_factory)[1] for scene in read_scenes(path)]


def resample_along(poses: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """(8, 3) poses placed at arc lengths ``distances`` (8,) along the polyline t0 -> ``poses`` (headings interpolated)."""
    full = np.vstack([np.zeros(3), poses])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(full[:, :2], axis=0), axis=-1))])
    d = np.clip(distances, 0.0, s[-1])
    return np.stack([np.interp(d, s, full[:, 0]), np.interp(d, s, full[:, 1]), np.interp(d, s, np.unwrap(full[:, 2]))], axis=-1)


def braking(poses: np.ndarray, v0: float, decel: float) -> np.ndarray:
    """The same path as ``poses`` driven from ``v0`` m/s with constant deceleration ``decel`` m/s^2 to a stop."""
    t = EGO_FUTURE_TIMES
    tt = np.minimum(t, v0 / decel)
    return resample_along(poses, v0 * tt - 0.5 * decel * tt**2)


def shift_toward(poses: np.ndarray, target_line: np.ndarray) -> np.ndarray:
    """Moves (8, 3) ``poses`` smoothly onto the (P, 2) ``target_line`` over the first 3 s; headings from the new positions."""
    seg = np.linalg.norm(np.diff(target_line, axis=0), axis=-1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    fine = np.arange(0.0, s[-1], 0.25)
    target_line = np.column_stack([np.interp(fine, s, target_line[:, 0]), np.interp(fine, s, target_line[:, 1])])
    d = np.linalg.norm(poses[:, None, :2] - target_line[None], axis=-1)
    offset = target_line[np.argmin(d, axis=1)] - poses[:, :2]
    blend = 0.5 - 0.5 * np.cos(np.pi * np.clip(EGO_FUTURE_TIMES / 3.0, 0, 1))
    xy = poses[:, :2] + blend[:, None] * offset
    full = np.vstack([np.zeros(2), xy])
    h = np.arctan2(np.diff(full[:, 1]), np.diff(full[:, 0]))
    return np.column_stack([xy, h])


def left_change(scene: Scene) -> np.ndarray | None:
    """An expansion of ``scene`` that changes into its same-direction left neighbour lane, or None if it has none."""
    from fte_pipeline.cot.path import SweptPath, match_lanes

    lane = int(match_lanes(scene.map, SweptPath.of_scene(scene, scene.ego.future_poses).poses).lane_at_time[0])
    if lane < 0 or scene.map.lane_left_neighbors[lane] < 0 or np.linalg.norm(scene.ego.velocity) < 3 or abs(scene.ego.future_poses[-1, 2]) > 0.3:
        return None  # (a turning GT shifted toward a straight neighbour is no lane change)
    left = int(scene.map.lane_left_neighbors[lane])
    own, other = scene.map.lane_centerlines[lane], scene.map.lane_centerlines[left]
    if np.dot(own[-1] - own[0], other[-1] - other[0]) <= 0:
        return None  # an oncoming lane linked as neighbour
    line = np.vstack([other] + [scene.map.lane_centerlines[int(s)] for s in scene.map.lane_successors[left]])
    return shift_toward(scene.ego.future_poses, line)


def write_select_stage(run_dir, scene_paths) -> None:
    """A completed ``select`` stage for ``run_dir``: per scene the human GT, a braking and (where possible) a
    lane-change-left expansion, all selected, in the documented schema, with its manifest."""
    import json
    from pathlib import Path

    import pyarrow as pa
    import pyarrow.parquet as pq

    from fte_pipeline.scene.codec import poses_to_arrow
    from fte_pipeline.scene.io import read_scenes

    out = Path(run_dir) / "select"
    out.mkdir(parents=True, exist_ok=True)
    shards = {}
    for i, path in enumerate(scene_paths):
        rows, poses = [], []
        for s in read_scenes(path):
            v0 = float(np.linalg.norm(s.ego.velocity))
            cands = [(f"{s.token}:human", "human", s.ego.command_name, s.ego.future_poses)]
            if v0 > 2:
                cands.append((f"{s.token}:{s.ego.command_name}:0.5:0", "intra", s.ego.command_name, braking(s.ego.future_poses, v0, 2.5)))
            lc = left_change(s)
            if lc is not None:
                cands.append((f"{s.token}:left:1:0", "inter", "left", lc))
            for cid, kind, intent, p in cands:
                rows.append({"token": s.token, "candidate_id": cid, "kind": kind, "intent": intent, "selected": True, "drop_reason": ""})
                poses.append(p)
        table = pa.table({**{c: [r[c] for r in rows] for c in rows[0]}, "poses": poses_to_arrow(np.array(poses))})
        name = f"selected-{i:05d}-of-{len(scene_paths):05d}.parquet"
        pq.write_table(table, out / name)
        shards[name] = {"index": i, "status": "done"}
    from fte_pipeline.runner.manifest import manifest_path

    manifest_path(out).write_text(json.dumps({"stage": "select", "status": "complete", "shards": shards}))
