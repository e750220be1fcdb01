"""Windowing (Recording -> Scenes), map cropping, route + command, validation: synthetic and real AV2 data."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from fte_pipeline.geometry.se2 import to_global
from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, DRIVABLE_LAYERS, MapLayer
from fte_pipeline.scene.io import scenes_to_table, table_to_scenes
from fte_pipeline.scene.validate import validate_scene
from fte_pipeline.sources.av2 import AV2SensorAdapter
from fte_pipeline.sources.base import Recording
from fte_pipeline.sources.map_ops import build_map, crop_map, lane_polygon, transform_map
from fte_pipeline.sources.route import build_route, driving_command
from fte_pipeline.sources.windowing import WindowConfig, cut_windows, scene_token, window_starts

REPO = Path(__file__).resolve().parents[1]
SAMPLE_AV2 = REPO / "data" / "sample" / "av2"
LEFT_TURN_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def _straight_lane(y: float, x0: float, x1: float) -> tuple[np.ndarray, np.ndarray]:
    xs = np.linspace(x0, x1, 11)
    center = np.stack([xs, np.full_like(xs, y)], axis=1)
    return center, lane_polygon(center + [0, 1.75], center - [0, 1.75])


def _synthetic(num_steps: int = 100, speed: float = 5.0) -> Recording:
    """An ego driving +x at ``speed`` on lane "a" (successor "b"); a car 10 m ahead; a zero-size object."""
    c_a, p_a = _straight_lane(0.0, -100.0, 100.0)
    c_b, p_b = _straight_lane(0.0, 100.0, 300.0)
    c_far, p_far = _straight_lane(0.0, 2000.0, 2100.0)
    road = np.array([[-100.0, -5.0], [300.0, -5.0], [300.0, 5.0], [-100.0, 5.0]])
    m = build_map(
        ["a", "b", "far"], [c_a, c_b, c_far], [p_a, p_b, p_far], [False, False, False], ["VEHICLE"] * 3,
        ["NONE"] * 3, ["NONE"] * 3, [["b"], [], []], [[], ["a"], []], [None] * 3, [None] * 3,
        [("road", MapLayer.DRIVABLE_AREA, road, [])],
    )
    t = np.arange(num_steps) * 0.1
    ego = np.stack([speed * t, np.zeros(num_steps), np.zeros(num_steps)], axis=1)
    car = ego + [10.0, 0.0, 0.0]
    cone = np.tile([[5.0, 3.0, 0.0]], (num_steps, 1))
    return Recording(
        log_id="synthetic", source="test", map_location="nowhere", license="none", origin_file="synthetic.bin",
        timestamps_us=(np.arange(num_steps) * 100_000).astype(np.int64), ego_poses=ego,
        ego_velocities=np.tile([speed, 0.0], (num_steps, 1)), ego_accelerations=np.zeros((num_steps, 2)),
        ego_size=np.array([4.9, 2.0, 1.5]), track_ids=np.array(["car", "cone"], dtype=object),
        track_types=np.array(["vehicle", "traffic_cone"], dtype=object), track_sizes=np.array([[4.5, 2.0, 1.5], [0.0, 0.4, 0.7]]),
        track_poses=np.stack([car, cone]), track_velocities=np.tile([speed, 0.0], (2, num_steps, 1)) * [[[1]], [[0]]],
        track_valid=np.ones((2, num_steps), dtype=bool), map=m,
    )


def test_window_starts_grid():
    assert window_starts(156, 0.5) == list(range(15, 106, 5))  # 19 windows of a 15.5 s AV2 log
    assert len(window_starts(157, 0.5)) == 19
    assert window_starts(65, 0.5) == [] and window_starts(66, 0.5) == [15]
    assert window_starts(100, 0.5, camera_steps=[0, 3, 60]) == [0, 3, 15, 20, 25, 30, 35, 40, 45]
    with pytest.raises(ValueError):
        window_starts(100, 0.25)


def test_synthetic_windows_frames_and_agents():
    rec = _synthetic()
    scenes, failures = cut_windows(rec, WindowConfig(agent_radius=30.0))
    assert [s.timestamp_us for s in scenes] == [int(rec.timestamps_us[i]) for i in window_starts(100, 0.5)]
    s = scenes[1]  # t0 = step 20
    np.testing.assert_allclose(s.ego.history_poses[:, 0], [-7.5, -5.0, -2.5, 0.0], atol=1e-9)
    np.testing.assert_allclose(s.ego.future_poses[:, 0], 5.0 * np.arange(1, 9) * 0.5, atol=1e-9)
    np.testing.assert_allclose(s.ego.global_pose, [10.0, 0.0, 0.0])
    assert s.token == scene_token("test", "synthetic", 2_000_000) and len(s.token) == 16
    # the zero-size cone is dropped with a failure naming the file, scene and field; the car is kept
    assert list(s.agents.ids) == ["car"]
    np.testing.assert_allclose(s.agents.poses[0, AGENT_T0_INDEX], [10.0, 0.0, 0.0], atol=1e-9)
    assert len(failures) == len(scenes)
    assert {(f.source, f.field) for f in failures} == {("synthetic.bin", "agents.sizes")}
    assert failures[1].scene == s.token and "cone" in failures[1].error
    # map: the far lane is cropped away, topology remapped; the route follows a -> b, command straight
    assert list(s.map.lane_ids) == ["a", "b"] and list(s.map.lane_successors[0]) == [1]
    assert list(s.route.lane_ids) == ["a", "b"] and s.route.source == "gt_future"
    assert s.ego.command_name == "straight" and s.ego.command_source == "gt_future"
    assert validate_scene(s) == []


def test_nan_ego_pose_fails_only_the_windows_that_touch_it():
    rec = _synthetic()
    rec.ego_poses[70] = np.nan
    scenes, failures = cut_windows(rec)
    ego_failures = [f for f in failures if f.field == "ego_poses"]
    # windows t0 in [20, 85) that include step 70 in [t0 - 15, t0 + 50] fail: 20, 25, ..., 80 except none
    bad_t0 = [t for t in window_starts(100, 0.5) if t - 15 <= 70 <= t + 50]
    assert len(ego_failures) == len(bad_t0) and all("step 70" in f.error for f in ego_failures)
    assert len(scenes) == len(window_starts(100, 0.5)) - len(bad_t0) > 0


def test_camera_window_without_history_is_extrapolated():
    from fte_pipeline.scene.datatypes import Camera

    rec = _synthetic()
    rec.cameras = {0: Camera("CAM_FRONT", b"\xff\xd8\xff\xd9", 2, 2, np.eye(3), np.eye(4))}
    scenes, _ = cut_windows(rec)
    first = scenes[0]
    assert first.camera is not None and first.timestamp_us == 0
    assert first.ego.history_valid.tolist() == [False, False, False, True]
    np.testing.assert_allclose(first.ego.history_poses[:, 0], [-7.5, -5.0, -2.5, 0.0])
    assert all(s.camera is None for s in scenes[1:])


def test_command_rule_left_straight_right_unknown():
    s = np.arange(0.0, 60.0, 1.0)

    def arc(curv: float) -> np.ndarray:
        heading = curv * s
        xy = np.stack([np.cumsum(np.cos(heading)), np.cumsum(np.sin(heading))], axis=1)
        return np.concatenate([xy - xy[0], heading[:, None]], axis=1)

    assert driving_command(arc(0.0)).tolist() == [0, 1, 0, 0]
    assert driving_command(arc(0.02)).tolist() == [1, 0, 0, 0]
    assert driving_command(arc(-0.02)).tolist() == [0, 0, 1, 0]
    assert driving_command(arc(0.002)).tolist() == [0, 1, 0, 0]  # 0.4 m lateral at 20 m: straight
    assert driving_command(np.zeros((0, 3))).tolist() == [0, 0, 0, 1]
    assert driving_command(arc(0.0)[:10]).tolist() == [0, 0, 0, 1]  # route shorter than 20 m ahead
    assert driving_command(arc(0.0) + [0.0, 8.0, 0.0]).tolist() == [0, 0, 0, 1]  # route far from the ego


def test_route_given_by_source_is_kept_as_map_route():
    rec = _synthetic()
    m = transform_map(crop_map(rec.map, rec.ego_poses[20, :2], 100.0), rec.ego_poses[20])
    path = np.stack([np.linspace(0, 25, 51), np.zeros(51), np.zeros(51)], axis=1)
    route = build_route(m, path, np.array(["a"], dtype=object))
    assert route.source == "map" and list(route.lane_ids) == ["a"]
    assert route.centerline[0, 0] == pytest.approx(0.0, abs=1e-6) and route.centerline[-1, 0] == pytest.approx(90.0)


def test_crop_and_transform_map():
    rec = _synthetic()
    origin = np.array([150.0, 0.0, np.pi / 2])
    m = transform_map(crop_map(rec.map, origin[:2], 100.0), origin)
    assert list(m.lane_ids) == ["a", "b"]
    # global (150, 0) is the origin; global +x is local -y after a +90 degree heading
    back = to_global(np.concatenate([m.lane_centerlines[1], np.zeros((11, 1))], axis=1), origin)[:, :2]
    np.testing.assert_allclose(back, rec.map.lane_centerlines[1], atol=1e-9)
    assert m.lane_centerlines[1][-1, 1] == pytest.approx(-150.0)


@pytest.fixture(scope="module")
def sample_scenes():
    adapter = AV2SensorAdapter()
    out = {}
    for item in adapter.discover(SAMPLE_AV2):
        out[item.name] = cut_windows(adapter.load(item))
    return out


def test_real_windows_counts_and_properties(sample_scenes):
    assert len(sample_scenes) == 2
    for log, (scenes, failures) in sample_scenes.items():
        assert failures == []
        assert 19 <= len(scenes) <= 21, log
        assert len({s.token for s in scenes}) == len(scenes)
        for s in scenes:
            assert validate_scene(s) == []
            np.testing.assert_allclose(s.ego.history_poses[-1], 0.0, atol=1e-9)
            # agents near the ego exist at t0
            at_t0 = s.agents.valid[:, AGENT_T0_INDEX]
            assert (np.linalg.norm(s.agents.poses[at_t0, AGENT_T0_INDEX, :2], axis=1) < 30.0).any()
            # the ego at t0 lies inside a drivable-area polygon
            areas = s.map.areas_of(*DRIVABLE_LAYERS)
            assert any(Polygon(s.map.area_polygons[int(i)]).buffer(0).contains(Point(0.0, 0.0)) for i in areas)
            if np.linalg.norm(s.ego.velocity) > 2.0:  # a moving ego drives forward
                x = s.ego.future_poses[:, 0]
                assert x[0] > 0.5 and x[-1] > x[0] and np.all(np.diff(x) > -0.05)  # (braking to a stop: pose noise)
                assert np.all(np.diff(s.ego.history_poses[:, 0]) > 0)
        assert any(len(s.map.areas_of(MapLayer.INTERSECTION)) for s in scenes)
        assert any(len(s.map.areas_of(MapLayer.CROSSWALK)) for s in scenes)


def test_real_left_turn_gets_left_command(sample_scenes):
    scenes, _ = sample_scenes[LEFT_TURN_LOG]
    commands = [s.ego.command_name for s in scenes]
    # the ego brakes on a straight road, then waits to turn left at the intersection
    assert commands[0] == "straight" and commands[-1] == "left"
    assert {s.ego.command_source for s in scenes} == {"gt_future"}
    assert all(len(s.route.centerline) > 20 and s.route.source == "gt_future" for s in scenes)


def test_parquet_round_trip_gives_identical_typed_arrays(sample_scenes, tmp_path):
    import pyarrow.parquet as pq

    scenes = sample_scenes[LEFT_TURN_LOG][0][:4]
    pq.write_table(scenes_to_table(scenes), tmp_path / "x.parquet")
    back = list(table_to_scenes(pq.read_table(tmp_path / "x.parquet")))

    def same(a, b, path):
        if dataclasses.is_dataclass(a):
            for f in dataclasses.fields(a):
                same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
        elif isinstance(a, np.ndarray):
            assert isinstance(b, np.ndarray) and b.dtype == a.dtype and b.shape == a.shape, path
            assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), path
        else:
            assert type(a) is type(b) and a == b, path

    for a, b in zip(scenes, back):
        same(a, b, "scene")


def test_validate_names_scene_and_field_of_each_problem():
    scene = cut_windows(_synthetic(), WindowConfig(agent_radius=30.0))[0][0]
    scene.ego.future_poses[3, 1] = np.nan
    scene.ego.history_poses[-1, 0] = 0.3
    scene.ego.command = np.array([1, 1, 0, 0], dtype=np.int8)
    scene.agents.sizes[0, 0] = 0.0
    scene.map.lane_successors.values[0] = 7
    scene.route.source = "guess"
    problems = {p.field: p for p in validate_scene(scene)}
    assert set(problems) == {
        "ego.future_poses", "ego.history_poses", "ego.command", "agents.sizes", "map.lane_successors", "route.source"
    }
    assert all(p.scene == scene.token for p in problems.values())
    assert "index [3, 1]" in problems["ego.future_poses"].message


def test_route_at_a_branch_follows_the_path_and_prefers_straight_when_ambiguous():
    c_a, p_a = _straight_lane(0.0, -50.0, 0.0)
    c_b, p_b = _straight_lane(0.0, 0.0, 60.0)
    angle = np.linspace(0.0, np.pi / 2, 20)
    c_c = np.stack([15.0 * np.sin(angle), 15.0 * (1 - np.cos(angle))], axis=1)  # quarter circle to the left
    c_c = np.concatenate([c_c, c_c[-1] + np.stack([np.zeros(10), np.linspace(1.0, 40.0, 10)], axis=1)])
    p_c = lane_polygon(c_c + [0.0, 1.75], c_c - [0.0, 1.75])
    m = build_map(
        ["a", "b", "c"], [c_a, c_b, c_c], [p_a, p_b, p_c], [False, True, True], ["VEHICLE"] * 3, ["NONE"] * 3, ["NONE"] * 3,
        [["b", "c"], [], []], [[], ["a"], ["a"]], [None] * 3, [None] * 3, [],
    )
    short = np.stack([np.linspace(-10.0, 1.0, 12), np.zeros(12), np.zeros(12)], axis=1)  # stops at the branch
    route = build_route(m, short)
    assert list(route.lane_ids) == ["a", "b"] and driving_command(route.centerline).tolist() == [0, 1, 0, 0]
    turning = np.concatenate([short[:-1], np.concatenate([c_c[:20], angle[:, None]], axis=1)])  # takes the left turn
    route = build_route(m, turning)
    assert list(route.lane_ids) == ["a", "c"] and driving_command(route.centerline).tolist() == [1, 0, 0, 0]
