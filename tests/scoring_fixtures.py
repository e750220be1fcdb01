"""Hand-constructed Scene objects with first-principles geometry for the scoring tests.

World (ego t0 frame, x forward, y left): a straight road along x with lane 0 (ego lane, y = 0),
lane 1 (same direction, y = 3.5) and lane 2 (oncoming, y = 7.0), each 3.5 m wide, from x = -60 to
x = 200. The drivable area covers the three lanes exactly; optionally an INTERSECTION polygon.
The route is lane 0 with its centerline at y = 0.
"""

from __future__ import annotations

import numpy as np

from fte_pipeline.scene.datatypes import (
    AGENT_TIMES,
    EGO_FUTURE_TIMES,
    EGO_HISTORY_TIMES,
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
X_MIN, X_MAX = -60.0, 200.0


def _rect(x0, x1, y0, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def agent_track(x0: float, y0: float, vx: float, vy: float = 0.0, heading: float | None = None,
                valid: np.ndarray | None = None) -> dict:
    """Constant-velocity track on the 66-step agent grid (t = -1.5 .. 5.0 s)."""
    t = AGENT_TIMES
    h = np.arctan2(vy, vx) if heading is None and (vx or vy) else (heading or 0.0)
    poses = np.stack([x0 + vx * t, y0 + vy * t, np.full_like(t, h)], axis=1)
    vel = np.tile([vx, vy], (len(t), 1)).astype(np.float64)
    return {"poses": poses, "velocities": vel, "valid": np.ones(len(t), bool) if valid is None else valid}


def make_scene(
    token: str = "0000000000000000",
    speed: float = 10.0,
    agents: list[dict] | None = None,
    future: np.ndarray | None = None,
    intersection: np.ndarray | None = None,
    red_light_lane: bool = False,
    drivable: bool = True,
    route: bool = True,
) -> Scene:
    """A scene on the straight 3-lane road; ``agents`` items: dict(type, size, **agent_track(...))."""
    lanes_y = np.array([0.0, LANE_WIDTH, 2 * LANE_WIDTH])
    hw = LANE_WIDTH / 2
    centerlines = [np.stack([np.linspace(X_MIN, X_MAX, 261), np.full(261, y)], 1) for y in lanes_y[:2]]
    centerlines.append(np.stack([np.linspace(X_MAX, X_MIN, 261), np.full(261, lanes_y[2])], 1))
    polys = [_rect(X_MIN, X_MAX, y - hw, y + hw) for y in lanes_y]
    lane_ids = np.array(["lane0", "lane1", "lane2"], dtype=object)
    is_int = np.zeros(3, bool)
    if red_light_lane:  # a short connector polygon on the route, 30..40 m ahead, in lane 0
        lane_ids = np.append(lane_ids, "conn0")
        centerlines.append(np.array([[30.0, 0.0], [40.0, 0.0]]))
        polys.append(_rect(30.0, 40.0, -hw, hw))
        is_int = np.append(is_int, True)
    m = len(lane_ids)
    areas, layers, ids = [], [], []
    if drivable:
        areas.append(_rect(X_MIN, X_MAX, -hw, lanes_y[2] + hw))
        layers.append(int(MapLayer.DRIVABLE_AREA))
        ids.append("drivable0")
    if intersection is not None:
        areas.append(np.asarray(intersection, dtype=np.float64))
        layers.append(int(MapLayer.INTERSECTION))
        ids.append("intersection0")
    map_data = MapData(
        lane_ids=lane_ids,
        lane_centerlines=Ragged.from_list(centerlines),
        lane_polygons=Ragged.from_list(polys),
        lane_is_intersection=is_int,
        lane_types=np.array(["VEHICLE"] * m, dtype=object),
        lane_left_marks=np.array(["DASHED_WHITE"] * m, dtype=object),
        lane_right_marks=np.array(["DASHED_WHITE"] * m, dtype=object),
        lane_successors=Ragged.from_list([np.zeros(0)] * m, (), np.int64),
        lane_predecessors=Ragged.from_list([np.zeros(0)] * m, (), np.int64),
        lane_left_neighbors=np.array([1, -1, -1] + [-1] * (m - 3)),
        lane_right_neighbors=np.array([-1, 0, -1] + [-1] * (m - 3)),
        area_ids=np.array(ids, dtype=object),
        area_layers=np.array(layers, dtype=np.int8),
        area_polygons=Ragged.from_list(areas),
        area_holes=Ragged.empty(),
        area_hole_owner=np.zeros(0, dtype=np.int64),
    )
    xs = np.arange(-20.0, X_MAX, 1.0)
    route_lanes = np.array(["lane0"] + (["conn0"] if red_light_lane else []), dtype=object)
    route_obj = Route(
        lane_ids=route_lanes if route else np.zeros(0, dtype=object),
        centerline=np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], 1) if route else np.zeros((0, 3)),
        source="map",
    )
    if future is None:
        future = np.stack([speed * EGO_FUTURE_TIMES, np.zeros(8), np.zeros(8)], 1)
    ego = EgoState(
        history_poses=np.stack([speed * EGO_HISTORY_TIMES, np.zeros(4), np.zeros(4)], 1),
        history_velocities=np.tile([speed, 0.0], (4, 1)),
        history_accelerations=np.zeros((4, 2)),
        future_poses=np.asarray(future, dtype=np.float64),
        size=np.array([5.176, 2.297, 1.777]),
        command=np.array([0, 1, 0, 0], dtype=np.int8),
        command_source="route",
        global_pose=np.zeros(3),
    )
    agents = agents or []
    ag = Agents(
        ids=np.array([f"a{i}" for i in range(len(agents))], dtype=object),
        types=np.array([a["type"] for a in agents], dtype=object),
        sizes=np.array([a.get("size", (4.5, 2.0, 1.6)) for a in agents], dtype=np.float64).reshape(-1, 3),
        poses=np.array([a["poses"] for a in agents]).reshape(-1, len(AGENT_TIMES), 3),
        velocities=np.array([a["velocities"] for a in agents]).reshape(-1, len(AGENT_TIMES), 2),
        valid=np.array([a["valid"] for a in agents], dtype=bool).reshape(-1, len(AGENT_TIMES)),
    ) if agents else Agents.empty()
    lights = TrafficLights.empty()
    if red_light_lane:
        lights = TrafficLights(lane_ids=np.array(["conn0"], dtype=object), is_red=np.ones((1, 9), bool))
    return Scene(
        token=token, log_id="synthetic", source="synthetic", map_location="nowhere", timestamp_us=0,
        license="test", ego=ego, agents=ag, map=map_data, route=route_obj, traffic_lights=lights,
    )


def straight(speed: float, lateral: float = 0.0) -> np.ndarray:
    """(8, 3) constant-speed trajectory along x at lateral offset y."""
    return np.stack([speed * EGO_FUTURE_TIMES, np.full(8, lateral), np.zeros(8)], 1)


def sample_av2_windows(count: int, stride_parts: int, per_log: int | None = None) -> list:
    """Up to ``count`` real scenes of the bundled AV2 logs: every (windows // stride_parts)-th window of each log,
    at most ``per_log`` per log; [] where the sample is absent."""
    from pathlib import Path

    from fte_pipeline.sources.registry import get_adapter
    from fte_pipeline.sources.windowing import cut_windows

    root = Path(__file__).resolve().parents[1] / "data" / "sample" / "av2"
    if not root.exists():
        return []
    adapter = get_adapter("av2")
    scenes = []
    for item in adapter.discover(root):
        got = cut_windows(adapter.load(item))[0]
        scenes += got[:: max(1, len(got) // stride_parts)][:per_log]
    return scenes[:count]
