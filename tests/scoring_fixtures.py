"""Hand-built scoreable scenes and expand shards for the score-stage / server tests.

``road_scene``: a straight two-lane road along +x (ego lane centred on y = 0, a left lane on y = 3.5), one
ROADBLOCK polygon covering both lanes, the route along the ego lane, the ego driving at ``speed`` m/s, and a
parked car in the left lane 20 m ahead. ``unscoreable_scene``: the same ego with an empty map and no route.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from fte_pipeline.scene.codec import poses_to_arrow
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
)

LANE_WIDTH = 3.5


def straight(speed: float, lateral: float = 0.0) -> np.ndarray:
    """(8, 3) constant-speed trajectory whose lateral offset grows linearly to ``lateral`` at 4 s."""
    t = EGO_FUTURE_TIMES
    y = lateral * t / t[-1]
    heading = np.full_like(t, np.arctan2(lateral, speed * t[-1]))
    return np.stack([speed * t, y, heading], axis=-1)


def _ego(speed: float) -> EgoState:
    history = np.stack([np.array([-1.5, -1.0, -0.5, 0.0]) * speed, np.zeros(4), np.zeros(4)], -1)
    return EgoState(
        history_poses=history,
        history_velocities=np.tile([speed, 0.0], (4, 1)),
        history_accelerations=np.zeros((4, 2)),
        future_poses=straight(speed),
        size=np.array([5.176, 2.297, 1.777]),
        command=np.array([0, 1, 0, 0], np.int8),
        command_source="log",
        global_pose=np.array([100.0, 200.0, 0.0]),
    )


def _lane(y: float) -> np.ndarray:
    return np.stack([np.arange(-60.0, 121.0, 5.0), np.full(37, y)], -1)


def _road_map() -> MapData:
    half = LANE_WIDTH / 2
    lanes = [_lane(0.0), _lane(LANE_WIDTH)]
    polygons = [np.array([[-60, y - half], [120, y - half], [120, y + half], [-60, y + half]], float) for y in (0.0, LANE_WIDTH)]
    roadblock = np.array([[-60, -half], [120, -half], [120, LANE_WIDTH + half], [-60, LANE_WIDTH + half]], float)
    no_links = Ragged.from_list([[], []], (), np.int64)
    return MapData(
        lane_ids=np.array(["lane_0", "lane_1"], dtype=object),
        lane_centerlines=Ragged.from_list(lanes),
        lane_polygons=Ragged.from_list(polygons),
        lane_is_intersection=np.zeros(2, bool),
        lane_types=np.array(["VEHICLE", "VEHICLE"], dtype=object),
        lane_left_marks=np.array(["DASHED_WHITE", "SOLID_YELLOW"], dtype=object),
        lane_right_marks=np.array(["SOLID_WHITE", "DASHED_WHITE"], dtype=object),
        lane_successors=no_links,
        lane_predecessors=no_links,
        lane_left_neighbors=np.array([1, -1], np.int64),
        lane_right_neighbors=np.array([-1, 0], np.int64),
        area_ids=np.array(["roadblock_0"], dtype=object),
        area_layers=np.array([int(MapLayer.ROADBLOCK)], np.int8),
        area_polygons=Ragged.from_list([roadblock]),
        area_holes=Ragged.empty((2,)),
        area_hole_owner=np.zeros(0, np.int64),
    )


def _parked_car(x: float, y: float) -> Agents:
    n = len(AGENT_TIMES)
    return Agents(
        ids=np.array(["parked"], dtype=object),
        types=np.array(["vehicle"], dtype=object),
        sizes=np.array([[4.5, 1.9, 1.6]]),
        poses=np.tile([x, y, 0.0], (1, n, 1)),
        velocities=np.zeros((1, n, 2)),
        valid=np.ones((1, n), bool),
    )


def road_scene(token: str, speed: float = 6.0) -> Scene:
    """A scoreable straight-road scene (see the module docstring)."""
    centerline = np.stack([np.arange(-60.0, 121.0, 1.0), np.zeros(181), np.zeros(181)], -1)
    return Scene(
        token=token,
        log_id="log-" + token,
        source="navsim",
        map_location="test-city",
        timestamp_us=1_000_000,
        license="CC BY-NC-SA 4.0",
        ego=_ego(speed),
        agents=_parked_car(20.0, LANE_WIDTH),
        map=_road_map(),
        route=Route(np.array(["lane_0"], dtype=object), centerline, "map"),
    )


def unscoreable_scene(token: str) -> Scene:
    """The ego of :func:`road_scene` with no map areas, no lanes and no route."""
    e2, ei = Ragged.empty((2,)), Ragged.empty((), np.int64)
    no = np.zeros(0, dtype=object)
    empty = MapData(
        lane_ids=no, lane_centerlines=e2, lane_polygons=e2, lane_is_intersection=np.zeros(0, bool), lane_types=no,
        lane_left_marks=no, lane_right_marks=no, lane_successors=ei, lane_predecessors=ei,
        lane_left_neighbors=np.zeros(0, np.int64), lane_right_neighbors=np.zeros(0, np.int64), area_ids=no,
        area_layers=np.zeros(0, np.int8), area_polygons=e2, area_holes=e2, area_hole_owner=np.zeros(0, np.int64),
    )
    scene = road_scene(token)
    scene.map, scene.agents = empty, Agents.empty()
    scene.route = Route(np.zeros(0, dtype=object), np.zeros((0, 3)), "gt_future")
    return scene


def candidates_table(rows: list[tuple[str, str, str, float, int, np.ndarray]]) -> pa.Table:
    """An expand shard (docs/architecture.md) from (token, intent, kind, noise_scale, sample_index, poses) rows."""
    return pa.table(
        {
            "token": pa.array([r[0] for r in rows], pa.string()),
            "candidate_id": pa.array([f"{r[0]}:{r[1]}:{r[3]:g}:{r[4]}" for r in rows], pa.string()),
            "intent": pa.array([r[1] for r in rows], pa.string()),
            "kind": pa.array([r[2] for r in rows], pa.string()),
            "noise_scale": pa.array([r[3] for r in rows], pa.float64()),
            "sample_index": pa.array([r[4] for r in rows], pa.int32()),
            "seed": pa.array([1000 + i for i in range(len(rows))], pa.int64()),
            "poses": poses_to_arrow(np.stack([r[5] for r in rows]) if rows else np.zeros((0, 8, 3))),
        }
    )
