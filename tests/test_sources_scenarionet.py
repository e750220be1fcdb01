"""ScenarioNet adapter on real nuScenes data (bundled sample, plus the full shared set when present).

Rasters are decoded once per session (the packed-raster cache is keyed by content, so the sample and
shared copies of a map share one decode).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import shapely

from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, MapLayer, Scene
from fte_pipeline.sources import nuscenes_raster
from fte_pipeline.sources.base import SourceError
from fte_pipeline.sources.registry import get_adapter
from fte_pipeline.sources.safe_pickle import CorruptPickleError
from fte_pipeline.sources.scenarionet import ScenarioNetAdapter
from fte_pipeline.sources.windowing import WindowConfig, cut_windows

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "data/sample/nuscenes"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes_mini_scenarionet"
STATIONARY = {"scene-0553", "scene-1100"}

pytestmark = pytest.mark.skipif(not SAMPLE.exists(), reason="bundled nuScenes sample missing")


@pytest.fixture(scope="module", autouse=True)
def keep_all_rasters():
    """Every map decoded in this module stays cached (4 maps, ~370 MB packed), then the cache is freed."""
    size = nuscenes_raster.CACHE_SIZE
    nuscenes_raster.CACHE_SIZE = len(nuscenes_raster.MAP_RASTER_FILES)
    yield
    nuscenes_raster.CACHE_SIZE = size
    nuscenes_raster.clear_cache()


def _cut(rec) -> list[Scene]:
    scenes, failures = cut_windows(rec, WindowConfig())
    assert failures == []
    return scenes


@pytest.fixture(scope="module")
def sample_recordings():
    adapter = ScenarioNetAdapter()
    return {rec.log_id: rec for rec in (adapter.load(p) for p in adapter.discover(SAMPLE))}


@pytest.fixture(scope="module")
def sample_scenes(sample_recordings):
    return {log_id: _cut(rec) for log_id, rec in sample_recordings.items()}


@pytest.fixture(scope="module")
def shared_recordings():
    if not SHARED.exists():
        pytest.skip("shared nuScenes data missing")
    adapter = ScenarioNetAdapter()
    return [adapter.load(p) for p in adapter.discover(SHARED)]


def _drivable(scene: Scene):
    m = scene.map
    polys = []
    for i in m.areas_of(MapLayer.DRIVABLE_AREA):
        holes = [m.area_holes[int(j)] for j in np.flatnonzero(m.area_hole_owner == i)]
        polys.append(shapely.Polygon(m.area_polygons[int(i)], holes))
    return shapely.union_all(polys)


# ------------------------------------------------------------------------------------- real data


def test_registered_and_discovers_sample():
    adapter = get_adapter("scenarionet")
    assert isinstance(adapter, ScenarioNetAdapter)
    assert [p.name for p in adapter.discover(SAMPLE)] == [
        "sd_nuscenes_v1.0-mini_scene-0061.pkl",
        "sd_nuscenes_v1.0-mini_scene-1077.pkl",
    ]


def test_every_shared_scene_loads_and_windows(shared_recordings):
    assert len(shared_recordings) == 10
    counts = {rec.log_id: len(_cut(rec)) for rec in shared_recordings}
    # 25-28 regular windows per ~20 s scene, plus the camera window of scene-0061 at its t = 0
    assert all(25 <= n <= 28 for n in counts.values())
    assert 265 <= sum(counts.values()) <= 275
    for rec in shared_recordings:
        moved = np.linalg.norm(rec.ego_poses[-1, :2] - rec.ego_poses[0, :2])
        assert (moved < 2.0) == (rec.log_id in STATIONARY), rec.log_id
        assert rec.source == "nuscenes" and rec.map_location in nuscenes_raster.MAP_RASTER_FILES
        assert np.all(np.diff(rec.timestamps_us) == 100_000)


def test_recording_contract(sample_recordings):
    rec = sample_recordings["scene-0061"]
    t, n = rec.num_steps, len(rec.track_ids)
    # 191 steps; the last 3 (keyframe poses after the CAN-bus pose ends, 0.35 m off) are cut
    assert t == 188 and rec.map_location == "singapore-onenorth"
    np.testing.assert_allclose(rec.ego_size, [4.08, 1.73, 1.56])
    assert rec.track_poses.shape == (n, t, 3) and rec.track_valid.shape == (n, t)
    assert set(rec.track_types) <= {"vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier"}
    assert {"vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier"} <= set(rec.track_types)
    # invalid steps hold zeros, valid ones real map coordinates
    assert np.all(rec.track_poses[~rec.track_valid] == 0.0)
    assert np.all(np.abs(rec.track_poses[rec.track_valid][:, :2]).max(axis=1) > 1.0)
    assert np.all(rec.track_sizes > 0)
    # body-frame ego velocity: forward, small lateral part, speed matching the position change
    speed = np.linalg.norm(np.diff(rec.ego_poses[:, :2], axis=0), axis=1) / 0.1
    assert np.all(rec.ego_velocities[:, 0] > 0)
    assert np.abs(rec.ego_velocities[:, 1]).max() < 0.5
    central = 0.5 * (speed[1:] + speed[:-1])
    assert np.abs(rec.ego_velocities[1:-1, 0] - central).mean() < 0.3
    # smoothed derivatives: the raw second differences of these poses spike past 7 m/s^2
    raw_acc = np.diff(central) / 0.1
    assert np.abs(raw_acc).max() > 5.0 and np.abs(rec.ego_accelerations[:, 0]).max() < 3.0


def test_gt_future_of_moving_ego_goes_forward(sample_scenes):
    for scenes in sample_scenes.values():
        for scene in scenes:
            if scene.ego.velocity[0] > 2.0:
                future = scene.ego.future_poses
                assert future[-1, 0] > 5.0
                assert np.all(np.diff(future[:, 0]) > 0)
                assert abs(future[0, 1]) < 0.5  # 0.5 s ahead stays close to the heading line


def test_ego_inside_drivable_area(sample_scenes):
    for scenes in sample_scenes.values():
        for scene in scenes:
            area = _drivable(scene)
            assert area.contains(shapely.Point(0.0, 0.0)), scene.token
            assert area.contains(shapely.points(scene.ego.future_poses[:, :2])).all(), scene.token


def test_raster_drivable_area_has_holes_and_fallback(sample_recordings, tmp_path):
    rec = sample_recordings["scene-0061"]
    m = rec.map
    drivable = m.areas_of(MapLayer.DRIVABLE_AREA)
    assert len(drivable) >= 1 and np.isin(m.area_hole_owner, drivable).sum() >= 3
    assert str(m.area_ids[drivable[0]]).startswith("drivable_area_")
    # without rasters: union of the lane polygons; the ego is still on it
    plain = ScenarioNetAdapter(raster_dir=tmp_path).load(Path(rec.origin_file))
    assert all(str(a).startswith("lane_union_") for a in plain.map.area_ids[plain.map.areas_of(MapLayer.DRIVABLE_AREA)])
    union = shapely.union_all(
        [shapely.Polygon(plain.map.area_polygons[int(i)]) for i in plain.map.areas_of(MapLayer.DRIVABLE_AREA)]
    )
    assert union.buffer(0.5).contains(shapely.points(plain.ego_poses[:, :2])).all()


def test_raster_decoder_matches_opencv():
    import cv2

    path = SAMPLE / "maps" / nuscenes_raster.MAP_RASTER_FILES["singapore-onenorth"]
    raster = nuscenes_raster.load_packed_raster(path)
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert (raster.height, raster.width) == image.shape
    np.testing.assert_array_equal(raster.crop(3003, 7001, 5011, 9004), image[7001:9004, 3003:5011] > 127)


def test_lane_map(sample_recordings):
    m = sample_recordings["scene-0061"].map
    assert m.num_lanes > 100 and len(m.lane_polygons) == m.num_lanes
    assert np.all(m.lane_polygons.lengths() >= 3)
    # lane connectors (no polygon in the nuScenes conversion) are intersection lanes, topology links them
    assert 0 < m.lane_is_intersection.sum() < m.num_lanes
    assert m.lane_successors.lengths().sum() > m.num_lanes // 2
    # Singapore drives on the left: the yellow road divider is on the lanes' right
    assert (m.lane_right_marks == "SOLID_YELLOW").sum() > 10 * max((m.lane_left_marks == "SOLID_YELLOW").sum(), 1)
    # the converter's drivable-area outlines are road edges; unmarked intersection lanes have no paint
    assert {"DASHED_WHITE", "ROAD_EDGE"} <= set(m.lane_left_marks) | set(m.lane_right_marks)
    assert "NONE" in set(m.lane_left_marks[m.lane_is_intersection])
    assert "NONE" not in set(m.lane_left_marks[~m.lane_is_intersection])
    # geometric neighbours: same-direction lanes, separated by a dashed lane divider
    has_left = np.flatnonzero(m.lane_left_neighbors >= 0)
    assert len(has_left) >= 20 and not m.lane_is_intersection[m.lane_left_neighbors[has_left]].any()
    assert np.mean(m.lane_left_marks[has_left] == "DASHED_WHITE") > 0.9


def test_agents_near_ego(sample_scenes):
    config = WindowConfig()
    for scenes in sample_scenes.values():
        for scene in scenes:
            a = scene.agents
            assert len(a) > 0
            # kept agents come within agent_radius of the ego somewhere on its 6.5 s window path
            travel = np.linalg.norm(scene.ego.history_poses[0, :2]) + 1.25 * np.linalg.norm(scene.ego.future_poses[-1, :2])
            dist = np.where(a.valid, np.linalg.norm(a.poses[..., :2], axis=-1), np.inf).min(axis=1)
            assert np.all(dist <= config.agent_radius + travel + 1.0)
    first = sample_scenes["scene-0061"][0]
    at_t0 = first.agents.valid[:, AGENT_T0_INDEX]
    close = np.linalg.norm(first.agents.poses[at_t0, AGENT_T0_INDEX, :2], axis=1) < 30.0
    assert close.sum() >= 5


def test_camera_attached_to_one_scene_0061_sample(sample_recordings, sample_scenes):
    assert list(sample_recordings["scene-0061"].cameras) == [0]
    assert sample_recordings["scene-1077"].cameras == {}
    with_camera = [s for scenes in sample_scenes.values() for s in scenes if s.camera is not None]
    assert len(with_camera) == 1
    scene = with_camera[0]
    assert scene.log_id == "scene-0061" and scene.timestamp_us == 0
    assert scene.ego.history_valid.tolist() == [False, False, False, True]
    cam = scene.camera
    assert cam.name == "CAM_FRONT" and (cam.width, cam.height) == (1600, 900) and cam.jpeg[:2] == b"\xff\xd8"
    fx, fy, cx, cy = cam.intrinsics[0, 0], cam.intrinsics[1, 1], cam.intrinsics[0, 2], cam.intrinsics[1, 2]
    assert 1000 < fx == fy < 1500 and 700 < cx < 900 and 400 < cy < 600
    # mounted ~1.7 m ahead of the rear axle, ~1.5 m up, optical axis (camera z) looking forward
    assert 1.0 < cam.sensor2ego[0, 3] < 2.5 and 1.0 < cam.sensor2ego[2, 3] < 2.0
    assert cam.sensor2ego[:3, 2] @ np.array([1.0, 0.0, 0.0]) > 0.99


def test_corrupt_and_truncated_pickles_name_the_file(tmp_path):
    source = SAMPLE / "scenarionet/sd_nuscenes_v1.0-mini_scene-1077.pkl"
    truncated = tmp_path / "sd_nuscenes_truncated.pkl"
    truncated.write_bytes(source.read_bytes()[:100_000])
    adapter = ScenarioNetAdapter()
    with pytest.raises(CorruptPickleError, match="sd_nuscenes_truncated.pkl.*corrupt or truncated"):
        adapter.load(truncated)
    garbage = tmp_path / "sd_garbage.pkl"
    garbage.write_bytes(b"\x80\x04not really")
    results = list(adapter.load_all([garbage, truncated]))
    assert all(isinstance(r, SourceError) for r in results)
    assert [Path(r.source).name for r in results] == ["sd_garbage.pkl", "sd_nuscenes_truncated.pkl"]


# -------------------------------------------------------------------------- synthetic formats


def _scenario(dt: float, steps: int, dataset: str, **extra) -> dict:
    """A straight-driving ego at 10 m/s (box centre at x = 10 t) and one car ahead, valid half the time."""
    t = np.arange(steps) * dt
    ego_xy = np.stack([10.0 * t, np.zeros(steps), np.zeros(steps)], axis=1)
    car_valid = (np.arange(steps) < steps // 2).astype(np.float64)
    car_xy = np.stack([20.0 + 5.0 * t, np.full(steps, 3.0), np.zeros(steps)], axis=1) * car_valid[:, None]

    def track(kind, pos, valid, size):
        return {
            "type": kind,
            "state": {
                "position": pos, "heading": np.zeros(steps), "velocity": np.tile([5.0, 0.0], (steps, 1)) * valid[:, None],
                "valid": valid, "length": np.full(steps, size[0]) * valid, "width": np.full(steps, size[1]) * valid,
                "height": np.full(steps, size[2]) * valid,
            },
            "metadata": {},
        }

    lane = np.stack([np.linspace(-10, 200, 50), np.zeros(50)], axis=1)
    return {
        "id": "synthetic", "version": "test", "length": steps,
        "metadata": {"dataset": dataset, "sample_rate": dt, "ts": t, "sdc_id": "ego", **extra},
        "tracks": {
            "ego": track("VEHICLE", ego_xy, np.ones(steps), (5.0, 2.0, 1.8)),
            "car": track("VEHICLE", car_xy, car_valid, (4.5, 1.9, 1.5)),
            "cone": track("TRAFFIC_CONE", car_xy * 0 + [30.0, -2.0, 0.0], np.ones(steps), (0.3, 0.3, 0.7)),
        },
        "map_features": {
            "lane_a": {"type": "LANE_SURFACE_STREET", "polyline": lane, "width": np.full((50, 2), 1.8), "exit_lanes": [], "entry_lanes": [],
                       "left_boundaries": [{"lane_start_index": "0", "lane_end_index": "49", "boundary_type": "ROAD_LINE_BROKEN_SINGLE_WHITE",
                                            "boundary_feature_id": "line_1"}]},
            "line_1": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": lane + [0.0, 1.8]},
            "cw": {"type": "CROSSWALK", "polygon": np.array([[50.0, -3], [53, -3], [53, 3], [50, 3]])},
        },
        "dynamic_map_states": {
            "7": {"type": "TRAFFIC_LIGHT", "lane": 7, "state": {"object_state": ["LANE_STATE_STOP"] * (steps // 2) + ["LANE_STATE_GO"] * (steps - steps // 2)}}
        },
    }


def _load(tmp_path, scenario: dict):
    path = tmp_path / "sd_synthetic.pkl"
    path.write_bytes(pickle.dumps(scenario, protocol=4))
    return ScenarioNetAdapter().load(path)


def test_20hz_box_centre_scenario_is_resampled_to_10hz(tmp_path):
    rec = _load(tmp_path, _scenario(0.05, 161, "nuplan", map="us-nv-las-vegas-strip"))  # 8 s at 20 Hz
    assert rec.num_steps == 81 and np.all(np.diff(rec.timestamps_us) == 100_000)
    assert rec.source == "nuplan" and rec.map_location == "us-nv-las-vegas-strip"
    # nuPlan / Waymo store the ego box centre: moved back to the rear axle
    np.testing.assert_allclose(rec.ego_poses[:, 0], 10.0 * np.arange(81) * 0.1 - 1.461, atol=1e-9)
    np.testing.assert_allclose(rec.ego_velocities, np.tile([10.0, 0.0], (81, 1)), atol=1e-9)
    np.testing.assert_allclose(rec.ego_accelerations, 0.0, atol=1e-9)
    np.testing.assert_allclose(rec.ego_size, [5.0, 2.0, 1.8])
    car = list(rec.track_ids).index("car")
    assert rec.track_valid[car].sum() == 40  # source steps 0..79 valid -> 10 Hz steps 0..39
    assert np.all(rec.track_poses[car, 40:] == 0.0)
    np.testing.assert_allclose(rec.track_velocities[car, :40], np.tile([5.0, 0.0], (40, 1)))  # measured, kept
    assert list(rec.track_types) == ["vehicle", "traffic_cone"]
    np.testing.assert_allclose(rec.track_sizes[car], [4.5, 1.9, 1.5])
    # traffic lights: lane ids as strings, red while STOP
    assert list(rec.traffic_light_lane_ids) == ["7"] and rec.traffic_light_red.shape == (1, 81)
    assert rec.traffic_light_red[0, :40].all() and not rec.traffic_light_red[0, 41:].any()
    # map: polygon from the widths, mark from the boundary, crosswalk area, drivable area from lanes
    m = rec.map
    assert m.lane_left_marks.tolist() == ["DASHED_WHITE"] and m.lane_right_marks.tolist() == ["UNKNOWN"]
    ring = m.lane_polygons[0]
    assert np.isclose(ring[:, 1].max(), 1.8) and np.isclose(ring[:, 1].min(), -1.8)
    assert set(m.area_layers[m.areas_of(MapLayer.CROSSWALK)]) == {int(MapLayer.CROSSWALK)}
    assert len(m.areas_of(MapLayer.DRIVABLE_AREA)) == 1


def test_malformed_scenarios_raise_source_errors(tmp_path):
    bad_sdc = _scenario(0.1, 30, "waymo")
    bad_sdc["metadata"]["sdc_id"] = "nobody"
    with pytest.raises(SourceError, match="sdc_id") as info:
        _load(tmp_path, bad_sdc)
    assert info.value.field == "metadata.sdc_id" and info.value.scene == "synthetic"
    bad_shape = _scenario(0.1, 30, "waymo")
    bad_shape["tracks"]["car"]["state"]["heading"] = np.zeros(29)
    with pytest.raises(SourceError, match="tracks.car.state.heading"):
        _load(tmp_path, bad_shape)
    bad_rate = _scenario(0.1, 30, "waymo")
    bad_rate["metadata"]["sample_rate"] = 0.2
    with pytest.raises(SourceError, match="sample_rate"):
        _load(tmp_path, bad_rate)


# ------------------------------------------------------------------------------ ingest stage


def test_ingest_stage_end_to_end_is_deterministic(tmp_path):
    from fte_pipeline.runner.executor import run_stage
    from fte_pipeline.scene.io import read_scenes

    options = {"sources": [{"type": "scenarionet", "root": str(SAMPLE)}]}
    manifests = [run_stage("ingest", tmp_path / name, options, show_progress=False) for name in ("a", "b")]
    assert manifests[0]["num_failures"] == 0
    shards = sorted((tmp_path / "a" / "ingest").glob("scenes-*.parquet"))
    assert len(shards) == 2
    for shard in shards:
        assert shard.read_bytes() == (tmp_path / "b" / "ingest" / shard.name).read_bytes()
    scenes = [s for shard in shards for s in read_scenes(shard)]
    assert len(scenes) == 26 + 27 and {s.source for s in scenes} == {"nuscenes"}
    (camera_scene,) = [s for s in scenes if s.camera is not None]
    original = (SAMPLE / "cam_front/n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg").read_bytes()
    assert camera_scene.camera.jpeg == original and camera_scene.log_id == "scene-0061"


def test_origin_shifted_nuscenes_scenario_gets_no_raster_or_camera(tmp_path):
    from fte_pipeline.sources.safe_pickle import load_pickle

    data = load_pickle(SAMPLE / "scenarionet/sd_nuscenes_v1.0-mini_scene-0061.pkl")
    start = data["tracks"]["ego"]["state"]["position"][0].copy()
    for track in data["tracks"].values():
        state = track["state"]
        state["position"] = np.where(state["valid"][:, None] > 0, state["position"] - start, 0.0)
    for feature in data["map_features"].values():
        for key in ("polyline", "polygon"):
            if key in feature:
                points = np.asarray(feature[key], dtype=np.float64)
                points[:, :2] -= start[:2]
                feature[key] = points
    folder = tmp_path / "scenarionet"
    folder.mkdir()
    (tmp_path / "maps").symlink_to(SAMPLE / "maps")
    (tmp_path / "cam_front").symlink_to(SAMPLE / "cam_front")
    path = folder / "sd_shifted.pkl"
    path.write_bytes(pickle.dumps(data, protocol=4))
    rec = ScenarioNetAdapter().load(path)
    assert rec.cameras == {}
    drivable_ids = [str(a) for a in rec.map.area_ids[rec.map.areas_of(MapLayer.DRIVABLE_AREA)]]
    assert drivable_ids and all(a.startswith("lane_union_") for a in drivable_ids)
    union = shapely.union_all([shapely.Polygon(rec.map.area_polygons[int(i)]) for i in rec.map.areas_of(MapLayer.DRIVABLE_AREA)])
    assert union.buffer(0.5).contains(shapely.points(rec.ego_poses[:, :2])).all()  # lane union, in the shifted frame


def test_lane_polygon_from_boundary_features(tmp_path):
    scenario = _scenario(0.1, 60, "waymo")
    lane = scenario["map_features"]["lane_a"]
    del lane["width"]
    lane["right_boundaries"] = [{"lane_start_index": "0", "lane_end_index": "49", "boundary_type": "ROAD_EDGE_BOUNDARY",
                                 "boundary_feature_id": "edge_1"}]
    scenario["map_features"]["edge_1"] = {"type": "ROAD_EDGE_BOUNDARY", "polyline": lane["polyline"] + [0.0, -2.2]}
    m = _load(tmp_path, scenario).map
    ring = m.lane_polygons[0]
    np.testing.assert_allclose([ring[:, 1].max(), ring[:, 1].min()], [1.8, -2.2], atol=1e-6)
    assert m.lane_left_marks.tolist() == ["DASHED_WHITE"] and m.lane_right_marks.tolist() == ["ROAD_EDGE"]


# ------------------------------------------------------------- current ScenarioNet (v1.2) layouts


def test_v12_merged_dataset_any_name_and_single_file(tmp_path):
    from scenarionet_fixtures import write_v12_dataset

    path = write_v12_dataset(tmp_path / "waymo_like")
    # a stray pickle of another kind beside it is not in the mapping and is not picked up
    (tmp_path / "waymo_like" / "merged_0" / "notes.pkl").write_bytes(pickle.dumps({"not": "a scenario"}))
    adapter = ScenarioNetAdapter()
    # the nested worker folder and the top level both list the file: found once, through the mapping
    assert adapter.discover(tmp_path / "waymo_like") == [path.resolve()]
    assert adapter.discover(path) == [path]  # a single file is a source too
    rec = adapter.load(path)
    assert rec.log_id == "scene-1077"
    assert len(_cut(rec)) >= 20


def test_folder_without_index_takes_every_pkl_but_camera_infos(tmp_path):
    from scenarionet_fixtures import sample_scenario

    (tmp_path / "scenarios").mkdir()
    (tmp_path / "scenarios" / "12345.pkl").write_bytes(pickle.dumps(sample_scenario()))
    (tmp_path / "cam").mkdir()
    (tmp_path / "cam" / "log.pkl").write_bytes(pickle.dumps({"infos": []}))
    (tmp_path / "cam" / "log__CAM_FRONT__1.jpg").write_bytes(b"")
    assert [p.name for p in ScenarioNetAdapter().discover(tmp_path)] == ["12345.pkl"]


def test_mapping_naming_a_missing_file_is_a_recorded_failure(tmp_path):
    from fte_pipeline.runner.executor import run_stage
    from scenarionet_fixtures import write_v12_dataset

    root = tmp_path / "ds"
    write_v12_dataset(root)
    (root / "dataset_mapping.pkl").write_bytes(pickle.dumps({"scenario_1077.pkl": "merged_0", "gone.pkl": "merged_0"}))
    manifest = run_stage(
        "ingest", tmp_path / "run", {"sources": [{"type": "scenarionet", "root": str(root)}]}, show_progress=False
    )
    assert manifest["status"] == "complete"
    assert manifest["num_rows"] >= 20
    (failure,) = manifest["failures"]
    assert failure["source"].endswith("gone.pkl") and "cannot read" in failure["error"]
