"""The model-free filter rules on hand-built roads: lane changes, marks, free space, branches, red lights."""

from __future__ import annotations

import numpy as np
import pytest

from fte_pipeline.filter.heuristic import analyze_scene, heuristic_answer, mark_crossable
from fte_pipeline.filter.parse import parse_answer
from fte_pipeline.scene.datatypes import (
    NUM_AGENT_STEPS,
    Agents,
    Camera,
    EgoState,
    MapData,
    MapLayer,
    Ragged,
    Route,
    Scene,
    TrafficLights,
)


def _arc(start: np.ndarray, heading: float, turn: float, radius: float = 10.0, n: int = 12) -> np.ndarray:
    """(n, 2) arc from ``start`` at ``heading`` turning by ``turn`` radians (left positive)."""
    side = np.sign(turn)
    centre = start + side * radius * np.array([-np.sin(heading), np.cos(heading)])
    angles = heading - side * np.pi / 2 + np.linspace(0.0, turn, n)
    return centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def _ring(line: np.ndarray, half: float = 1.75) -> np.ndarray:
    d = np.gradient(line, axis=0)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.linalg.norm(d, axis=1, keepdims=True)
    return np.concatenate([line + half * normal, (line - half * normal)[::-1]])


def road_scene(
    token: str = "0123456789abcdef",
    num_lanes: int = 2,
    ego_lane: int = 0,
    speed: float = 10.0,
    divider: str = "DASHED_WHITE",
    branch_at: float | None = None,
    branches: tuple[str, ...] = ("straight", "left", "right"),
    red: tuple[str, ...] = (),
    agents: list[tuple[float, float, str]] = (),
    with_camera: bool = False,
) -> Scene:
    """A straight road of ``num_lanes`` lanes (lane 0 leftmost, 3.5 m apart) running from x=-30 m to
    ``branch_at`` (or 80 m); the ego sits at the origin on the centreline of ``ego_lane`` (lanes are
    shifted so it does). With ``branch_at``, the ego lane ends there in connectors for ``branches``;
    ``red`` lists branches whose connector is red at t0. ``agents`` are (x, y, type) at t0, static."""
    end = branch_at if branch_at is not None else 80.0
    xs = np.linspace(-30.0, end, 12)
    lines = [np.stack([xs, np.full_like(xs, (ego_lane - i) * 3.5)], axis=1) for i in range(num_lanes)]
    ids = [f"lane{i}" for i in range(num_lanes)]
    left_marks = ["SOLID_YELLOW" if i == 0 else divider for i in range(num_lanes)]
    right_marks = [divider if i < num_lanes - 1 else "SOLID_WHITE" for i in range(num_lanes)]
    succ: list[list[int]] = [[] for _ in range(num_lanes)]
    is_int = [False] * num_lanes
    tl_ids, tl_red = [], []
    if branch_at is not None:
        start = lines[ego_lane][-1]
        shapes = {
            "straight": np.stack([np.linspace(end, end + 20.0, 8), np.full(8, start[1])], axis=1),
            "left": _arc(start, 0.0, np.pi / 2),
            "right": _arc(start, 0.0, -np.pi / 2),
        }
        for name in branches:
            succ[ego_lane].append(len(lines))
            lines.append(shapes[name])
            ids.append(f"conn_{name}")
            left_marks.append("NONE")
            right_marks.append("NONE")
            succ.append([])
            is_int.append(True)
            tl_ids.append(f"conn_{name}")
            tl_red.append(name in red)
    n = len(lines)
    neighbours_left = [i - 1 if 0 < i < num_lanes else -1 for i in range(n)]
    neighbours_right = [i + 1 if i < num_lanes - 1 else -1 for i in range(n)]
    pred: list[list[int]] = [[] for _ in range(n)]
    for a, bs in enumerate(succ):
        for b in bs:
            pred[b].append(a)
    rings = [_ring(line) for line in lines]
    road = np.array([[-30.0, 5.0], [end, 5.0], [end, -(num_lanes * 3.5) - 2.0], [-30.0, -(num_lanes * 3.5) - 2.0]])
    road[:, 1] += ego_lane * 3.5
    m = MapData(
        lane_ids=np.array(ids, dtype=object),
        lane_centerlines=Ragged.from_list(lines),
        lane_polygons=Ragged.from_list(rings),
        lane_is_intersection=np.array(is_int),
        lane_types=np.array(["VEHICLE"] * n, dtype=object),
        lane_left_marks=np.array(left_marks, dtype=object),
        lane_right_marks=np.array(right_marks, dtype=object),
        lane_successors=Ragged.from_list(succ, (), np.int64),
        lane_predecessors=Ragged.from_list(pred, (), np.int64),
        lane_left_neighbors=np.array(neighbours_left, np.int64),
        lane_right_neighbors=np.array(neighbours_right, np.int64),
        area_ids=np.array(["road"], dtype=object),
        area_layers=np.array([int(MapLayer.ROADBLOCK)], np.int8),
        area_polygons=Ragged.from_list([road]),
        area_holes=Ragged.empty(),
        area_hole_owner=np.zeros(0, np.int64),
    )
    k = len(agents)
    poses = np.zeros((k, NUM_AGENT_STEPS, 3))
    for j, (x, y, _) in enumerate(agents):
        poses[j, :, 0], poses[j, :, 1] = x, y
    objects = Agents(
        ids=np.array([f"a{j}" for j in range(k)], dtype=object),
        types=np.array([t for _, _, t in agents], dtype=object),
        sizes=np.tile([4.5, 1.9, 1.6], (k, 1)),
        poses=poses,
        velocities=np.zeros((k, NUM_AGENT_STEPS, 2)),
        valid=np.ones((k, NUM_AGENT_STEPS), bool),
    )
    history = np.stack([np.array([-1.5, -1.0, -0.5, 0.0]) * speed, np.zeros(4), np.zeros(4)], -1)
    future_t = np.arange(1, 9) * 0.5
    ego = EgoState(
        history_poses=history, history_velocities=np.tile([speed, 0.0], (4, 1)), history_accelerations=np.zeros((4, 2)),
        future_poses=np.stack([speed * future_t, np.zeros(8), np.zeros(8)], -1), size=np.array([4.9, 2.0, 1.8]),
        command=np.array([0, 1, 0, 0], np.int8), command_source="log", global_pose=np.zeros(3),
    )
    lights = TrafficLights(np.array(tl_ids, dtype=object), np.tile(np.array(tl_red, bool)[:, None], (1, 9))) if tl_ids else TrafficLights.empty()
    camera = None
    if with_camera:
        import io

        from PIL import Image

        buf = io.BytesIO()
        Image.new("RGB", (64, 48), (90, 120, 150)).save(buf, format="JPEG")
        camera = Camera("CAM_F0", buf.getvalue(), 64, 48, np.eye(3), np.eye(4))
    return Scene(
        token=token, log_id="log", source="test", map_location="test", timestamp_us=0, license="test", ego=ego,
        agents=objects, map=m, route=Route(np.zeros(0, dtype=object), np.zeros((0, 3)), "gt_future"),
        traffic_lights=lights, camera=camera,
    )


def _answer(scene: Scene):
    return parse_answer(heuristic_answer(scene))


def test_single_lane_straight_road_is_not_challenging():
    a = _answer(road_scene(num_lanes=1))
    assert a.intent_phrases == ["continue straight"] and not a.non_lane_keeping and a.intents == ["straight"]


def test_dashed_divider_with_free_space_allows_a_lane_change():
    a = _answer(road_scene(num_lanes=2, ego_lane=0))
    assert a.intent_phrases == ["continue straight", "change lane right"] and a.non_lane_keeping
    assert a.intents == ["straight", "right"]
    b = _answer(road_scene(num_lanes=3, ego_lane=1))
    assert b.intent_phrases == ["continue straight", "change lane left", "change lane right"]
    assert "second of 3 same-direction lanes" in b.summary


@pytest.mark.parametrize("divider", ["SOLID_WHITE", "DOUBLE_SOLID_WHITE", "DASH_SOLID_WHITE"])
def test_solid_divider_forbids_the_lane_change(divider):
    # lane 0's right boundary; DASH_SOLID has its dashed half on the left, i.e. next to lane 0
    a = _answer(road_scene(num_lanes=2, ego_lane=0, divider=divider))
    if divider == "DASH_SOLID_WHITE":
        assert "change lane right" in a.intent_phrases
        assert "change lane left" not in _answer(road_scene(num_lanes=2, ego_lane=1, divider=divider)).intent_phrases
    else:
        assert a.intent_phrases == ["continue straight"] and not a.non_lane_keeping


def test_mark_crossable_sides_and_vocabularies():
    assert mark_crossable("DASHED_WHITE", "left") and mark_crossable("NONE", "right") and mark_crossable("UNKNOWN", "left")
    assert not mark_crossable("SOLID_YELLOW", "left") and not mark_crossable("DOUBLE_SOLID_YELLOW", "right")
    assert mark_crossable("SOLID_DASH_WHITE", "left") and not mark_crossable("SOLID_DASH_WHITE", "right")
    assert mark_crossable("ROAD_LINE_BROKEN_SINGLE_WHITE", "left") and not mark_crossable("ROAD_EDGE_BOUNDARY", "left")


def test_occupied_neighbour_lane_blocks_the_lane_change():
    blocked = analyze_scene(road_scene(num_lanes=2, ego_lane=0, agents=[(3.0, -3.5, "vehicle")]))
    assert blocked.lane_changes == {"right": False} and "occupied" in blocked.lane_change_reasons["right"]
    assert not blocked.challenging
    far = analyze_scene(road_scene(num_lanes=2, ego_lane=0, agents=[(60.0, -3.5, "vehicle")]))
    assert far.lane_changes == {"right": True} and far.challenging


def test_branch_within_the_next_four_seconds_gives_turn_intents():
    a = _answer(road_scene(num_lanes=1, speed=10.0, branch_at=25.0))
    assert a.intent_phrases == ["continue straight", "turn left", "turn right"] and a.non_lane_keeping
    assert a.intents == ["left", "straight", "right"]
    far = _answer(road_scene(num_lanes=1, speed=5.0, branch_at=35.0))  # 20 m of travel in 4 s: out of reach
    assert far.intent_phrases == ["continue straight"] and not far.non_lane_keeping


def test_branches_of_one_class_are_no_choice_and_red_light_is_lane_keeping():
    same = analyze_scene(road_scene(num_lanes=1, branch_at=20.0, branches=("straight",)))
    assert not same.challenging
    red = _answer(road_scene(num_lanes=1, branch_at=20.0, branches=("straight", "left"), red=("straight", "left")))
    assert red.intent_phrases == ["stop at the red light"] and not red.non_lane_keeping
    partial = _answer(road_scene(num_lanes=1, branch_at=20.0, branches=("straight", "right"), red=("straight",)))
    assert partial.intent_phrases == ["stop at the red light", "turn right"] and partial.non_lane_keeping


def test_off_map_ego_and_bad_indices():
    scene = road_scene(num_lanes=1)
    scene.map.lane_centerlines.values[:, 1] += 10.0  # the lane is 10 m away: the ego is on no lane
    a = analyze_scene(scene)
    assert a.ego_lane is None and a.intents == ["continue straight"] and not a.challenging
    bad = road_scene(num_lanes=2)
    bad.map.lane_left_neighbors[1] = 7
    with pytest.raises(ValueError, match="lane_left_neighbors"):
        analyze_scene(bad)


def test_summary_is_short_and_factual():
    text = heuristic_answer(road_scene(num_lanes=2, agents=[(20.0, 0.0, "vehicle"), (5.0, 6.0, "pedestrian")], branch_at=30.0))
    summary = parse_answer(text).summary
    assert len(summary.split()) <= 200
    assert "1 vehicles, 1 pedestrians" in summary and "20 m ahead in the ego lane" in summary and "intersection begins" in summary


def test_geometric_neighbour_fallback_and_oncoming_links():
    scene = road_scene(num_lanes=2, ego_lane=0)
    scene.map.lane_left_neighbors[:] = -1
    scene.map.lane_right_neighbors[:] = -1  # a map without neighbour links: the parallel lane is found by geometry
    a = analyze_scene(scene)
    assert a.lane_changes == {"right": True} and "first of 2 same-direction lanes" in parse_answer(heuristic_answer(scene)).summary
    oncoming = road_scene(num_lanes=2, ego_lane=0)
    oncoming.map.lane_centerlines.values[12:] = oncoming.map.lane_centerlines.values[12:][::-1]  # lane 1 runs the other way
    assert analyze_scene(oncoming).lane_changes == {}


def test_no_lane_change_inside_an_intersection():
    scene = road_scene(num_lanes=2, ego_lane=0)
    scene.map.lane_is_intersection[0] = True
    a = analyze_scene(scene)
    assert a.lane_changes == {"right": False} and "inside an intersection" in a.lane_change_reasons["right"]


def test_a_fast_car_closing_from_behind_blocks_the_lane_change():
    scene = road_scene(num_lanes=2, ego_lane=0, speed=10.0, agents=[(-25.0, -3.5, "vehicle")])
    assert analyze_scene(scene).lane_changes == {"right": True}  # same speed as the ego: the gap stays open
    scene.agents.velocities[0, :, 0] = 22.0  # 12 m/s faster: it reaches the ego within 2 s
    assert analyze_scene(scene).lane_changes == {"right": False}
