"""Ahead-of-time compile of the scorer's numba kernels (``python -m fte_pipeline.scoring.warmup``).

The kernels are ``cache=True``: compiled once, then loaded from ``__pycache__`` (about 0.5 s). ``make install``
runs this module so that the first score after a fresh install does not pay the compile (~20-45 s on
2 cores). It scores a synthetic straight road with one car ahead, a cone and a red route lane, with and
without a previous frame and with a given EP reference, which reaches every kernel of the scoring path (the fused
per-call kernels of ``scoring/fused.py``, map index, observation, PDM-Closed's compiled lead search and its proposal scoring).
"""

from __future__ import annotations

import time

import numpy as np

from fte_pipeline.scene.datatypes import (
    AGENT_TIMES, EGO_FUTURE_TIMES, EGO_HISTORY_TIMES, Agents, EgoState, MapData, MapLayer, Ragged, Route, Scene,
    TrafficLights,
)


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def warmup_scene() -> Scene:
    """A 2-lane straight road along x (ego frame), a car 25 m ahead, a cone, a red lane 40..50 m ahead."""
    xs = np.linspace(-50.0, 150.0, 201)
    lanes = [np.stack([xs, np.full_like(xs, y)], 1) for y in (0.0, 3.5)] + [np.array([[40.0, 0.0], [50.0, 0.0]])]
    polys = [_rect(-50.0, 150.0, -1.75, 1.75), _rect(-50.0, 150.0, 1.75, 5.25), _rect(40.0, 50.0, -1.75, 1.75)]
    n = len(lanes)
    strings = lambda v: np.array([v] * n, dtype=object)  # noqa: E731
    map_data = MapData(
        lane_ids=np.array(["l0", "l1", "c0"], dtype=object), lane_centerlines=Ragged.from_list(lanes),
        lane_polygons=Ragged.from_list(polys), lane_is_intersection=np.array([False, False, True]),
        lane_types=strings("VEHICLE"), lane_left_marks=strings("DASHED_WHITE"), lane_right_marks=strings("DASHED_WHITE"),
        lane_successors=Ragged.from_list([np.zeros(0)] * n, (), np.int64),
        lane_predecessors=Ragged.from_list([np.zeros(0)] * n, (), np.int64),
        lane_left_neighbors=np.array([1, -1, -1]), lane_right_neighbors=np.array([-1, 0, -1]),
        area_ids=np.array(["d0", "i0"], dtype=object),
        area_layers=np.array([int(MapLayer.DRIVABLE_AREA), int(MapLayer.INTERSECTION)], dtype=np.int8),
        area_polygons=Ragged.from_list([_rect(-50.0, 150.0, -1.75, 5.25), _rect(40.0, 50.0, -1.75, 5.25)]),
        area_holes=Ragged.empty(), area_hole_owner=np.zeros(0, dtype=np.int64),
    )
    t = AGENT_TIMES
    poses = np.stack([np.stack([25.0 + 5.0 * t, 0 * t, 0 * t], 1), np.stack([30.0 + 0 * t, 3.0 + 0 * t, 0 * t], 1)])
    agents = Agents(
        ids=np.array(["car", "cone"], dtype=object), types=np.array(["vehicle", "traffic_cone"], dtype=object),
        sizes=np.array([[4.5, 2.0, 1.6], [0.5, 0.5, 0.8]]), poses=poses,
        velocities=np.stack([np.tile([5.0, 0.0], (len(t), 1)), np.zeros((len(t), 2))]),
        valid=np.ones((2, len(t)), dtype=bool),
    )
    ego = EgoState(
        history_poses=np.stack([8.0 * EGO_HISTORY_TIMES, 0 * EGO_HISTORY_TIMES, 0 * EGO_HISTORY_TIMES], 1),
        history_velocities=np.tile([8.0, 0.0], (4, 1)), history_accelerations=np.zeros((4, 2)),
        future_poses=np.stack([8.0 * EGO_FUTURE_TIMES, 0 * EGO_FUTURE_TIMES, 0 * EGO_FUTURE_TIMES], 1),
        size=np.array([5.176, 2.297, 1.777]), command=np.array([0, 1, 0, 0], dtype=np.int8), command_source="route",
        global_pose=np.zeros(3),
    )
    route_x = np.arange(-20.0, 150.0, 1.0)
    return Scene(
        token="f7e0000000000000", log_id="warmup", source="synthetic", map_location="nowhere", timestamp_us=0,
        license="none", ego=ego, agents=agents, map=map_data,
        route=Route(np.array(["l0", "c0"], dtype=object), np.stack([route_x, 0 * route_x, 0 * route_x], 1), "map"),
        traffic_lights=TrafficLights(lane_ids=np.array(["c0"], dtype=object), is_red=np.ones((1, 9), bool)),
    )


def warmup() -> float:
    """Scores the warm-up scene (compiling and caching every kernel); returns the seconds it took."""
    from fte_pipeline.scoring.api import ScorerConfig, score_trajectories, simulate_candidates

    t0 = time.perf_counter()
    scene = warmup_scene()
    cands = np.stack([scene.ego.future_poses, scene.ego.future_poses * [1.5, 1.0, 1.0]])
    score_trajectories(scene, cands, config=ScorerConfig())  # the per-call kernel of the stage, search and server
    score_trajectories(scene, cands, reference=scene.ego.future_poses, config=ScorerConfig())  # a given EP reference
    previous = simulate_candidates(scene, cands)
    score_trajectories(scene, cands, config=ScorerConfig(), previous_states=previous)  # EC's rollout + columns
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"fte_pipeline.scoring.warmup: scorer kernels compiled and cached in {warmup():.1f} s")
