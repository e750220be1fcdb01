"""Argoverse 2 adapters on the bundled sample (and on ../shared/data when present)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.feather as feather
import pytest

from fte_pipeline.scene.datatypes import OBJECT_TYPES, MapLayer
from fte_pipeline.sources.av2 import AV2MotionForecastingAdapter, AV2SensorAdapter, load_av2_map
from fte_pipeline.sources.kinematics import ego_dynamics, masked_derivative
from fte_pipeline.sources.base import SourceError
from fte_pipeline.sources.registry import get_adapter
from fte_pipeline.sources.windowing import cut_windows

REPO = Path(__file__).resolve().parents[1]
SAMPLE_AV2 = REPO / "data" / "sample" / "av2"
SHARED_AV2 = REPO.parent / "shared" / "data" / "av2"
LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


@pytest.fixture(scope="module")
def recording():
    return AV2SensorAdapter().load(SAMPLE_AV2 / "sensor" / "val" / LOG)


def _copy_log(tmp_path: Path) -> Path:
    dst = tmp_path / LOG
    shutil.copytree(SAMPLE_AV2 / "sensor" / "val" / LOG, dst)
    for p in dst.rglob("*"):
        p.chmod(0o644 if p.is_file() else 0o755)
    return dst


def test_registry_and_discover():
    adapter = get_adapter("av2")
    assert isinstance(adapter, AV2SensorAdapter)
    items = adapter.discover(SAMPLE_AV2)
    assert [p.name for p in items] == sorted(p.name for p in items) and len(items) == 2
    with pytest.raises(KeyError, match="unknown source type"):
        get_adapter("kitti")


def test_recording_grid_ego_and_tracks(recording):
    r = recording
    assert r.source == "av2" and r.map_location == "PIT" and r.log_id == LOG
    assert r.num_steps == 156  # 15.5 s of sweeps at 10 Hz
    assert np.all(np.diff(r.timestamps_us) == 100_000)
    assert np.isfinite(r.ego_poses).all() and np.isfinite(r.ego_velocities).all()
    # the body-frame velocity agrees with the displacement between grid steps
    step = np.linalg.norm(np.diff(r.ego_poses[:, :2], axis=0), axis=1) / 0.1
    speed = np.linalg.norm(r.ego_velocities, axis=1)
    np.testing.assert_allclose(0.5 * (speed[1:] + speed[:-1]), step, atol=0.3)
    assert np.abs(r.ego_velocities[:, 1]).max() < 0.5  # no side-slip of the rear axle
    assert r.ego_velocities[0, 0] > 9.0 and speed.min() < 0.5 and speed[-1] > 3.0  # brakes to a stop, then turns
    np.testing.assert_allclose(r.ego_size, [4.877, 2.0, 1.473])
    n = len(r.track_ids)
    assert n > 50 and r.track_poses.shape == (n, 156, 3) and r.track_valid.any(axis=1).all()
    assert set(r.track_types) <= set(OBJECT_TYPES) and {"vehicle", "pedestrian", "bicycle"} <= set(r.track_types)
    assert (r.track_sizes > 0).all()
    assert np.isfinite(r.track_poses[r.track_valid]).all()
    # boxes land in the city frame: every valid box is within sensor range of the ego
    d = np.linalg.norm(r.track_poses[..., :2] - r.ego_poses[None, :, :2], axis=-1)
    assert d[r.track_valid].max() < 250.0


def test_map_lanes_areas_topology(recording):
    m = recording.map
    assert m.num_lanes == 183
    lane = 0
    center, poly = m.lane_centerlines[lane], m.lane_polygons[lane]
    half = len(poly) // 2 if len(poly) % 2 == 0 else None
    assert len(center) >= 2 and len(poly) >= 4 and half is not None
    # the centerline lies between its boundaries: its endpoints are the boundary midpoints
    left, right = poly[:half], poly[half:][::-1]
    np.testing.assert_allclose(center[0], 0.5 * (left[0] + right[0]), atol=1e-9)
    assert m.lane_is_intersection.sum() == 73
    linked = m.lane_successors.lengths() > 0
    assert linked.mean() > 0.8 and m.lane_successors.values.max() < m.num_lanes
    assert (m.lane_left_neighbors >= 0).any()
    layers = np.bincount(m.area_layers, minlength=len(MapLayer))
    assert layers[MapLayer.DRIVABLE_AREA] == 13 and layers[MapLayer.CROSSWALK] == 11 and layers[MapLayer.INTERSECTION] >= 1


def test_corrupt_feather_names_the_file(tmp_path):
    log = _copy_log(tmp_path)
    (log / "annotations.feather").write_bytes(b"ARROW1 but not really")
    with pytest.raises(SourceError) as err:
        AV2SensorAdapter().load(log)
    assert err.value.source.endswith("annotations.feather") and "unreadable Feather" in str(err.value)


def test_missing_column_and_missing_map_name_the_field(tmp_path):
    log = _copy_log(tmp_path)
    table = feather.read_table(log / "city_SE3_egovehicle.feather").drop_columns(["qz"])
    feather.write_feather(table, log / "city_SE3_egovehicle.feather")
    with pytest.raises(SourceError) as err:
        AV2SensorAdapter().load(log)
    assert err.value.field == "qz" and err.value.source.endswith("city_SE3_egovehicle.feather")
    log2 = _copy_log(tmp_path / "b")
    for f in (log2 / "map").glob("log_map_archive_*.json"):
        f.unlink()
    with pytest.raises(SourceError) as err:
        AV2SensorAdapter().load(log2)
    assert err.value.field == "map"


def test_bad_map_json_names_the_file(tmp_path):
    path = tmp_path / "log_map_archive_x.json"
    path.write_text('{"lane_segments": {"1": {"id": 1}}, "drivable_areas": {}, "pedestrian_crossings": {}}')
    with pytest.raises(SourceError) as err:
        load_av2_map(path)
    assert err.value.source == str(path) and "lane_segments.1" in err.value.field


def test_masked_derivative_uses_valid_neighbours_only():
    x = np.array([[0.0], [1.0], [2.0], [np.nan], [10.0], [12.0]])
    valid = np.array([True, True, True, False, True, True])
    v = masked_derivative(x, valid, dt=1.0)
    np.testing.assert_allclose(v[:, 0], [1.0, 1.0, 1.0, 0.0, 2.0, 2.0])
    batch = masked_derivative(np.array([[0.0, 1.0, 2.0, 9.0, 4.0, 5.0]])[..., None], valid[None], 0.1)[0, :, 0]
    np.testing.assert_allclose(batch, [10.0, 10.0, 10.0, 0.0, 10.0, 10.0])


def test_ego_dynamics_exact_on_smooth_motion_and_robust_to_jitter():
    t = np.arange(60) * 0.1
    heading = 0.3
    s = 5.0 * t + 0.5 * 1.2 * t**2  # 5 m/s, accelerating at 1.2 m/s^2 along a straight line
    poses = np.stack([s * np.cos(heading), s * np.sin(heading), np.full_like(t, heading)], axis=1)
    vel, acc = ego_dynamics(poses)
    np.testing.assert_allclose(vel[:, 0], 5.0 + 1.2 * t, atol=1e-9)
    np.testing.assert_allclose(acc[:, 0], 1.2, atol=1e-9)
    np.testing.assert_allclose(vel[:, 1], 0.0, atol=1e-9)
    jitter = poses.copy()
    jitter[::7, 0] += 0.05  # 5 cm localisation jumps: second differences would give +-10 m/s^2
    _, acc_j = ego_dynamics(jitter)
    assert np.abs(acc_j[:, 0] - 1.2).max() < 2.5
    bad = poses.copy()
    bad[10] = np.nan
    vel_b, _ = ego_dynamics(bad)
    assert np.isnan(vel_b[10]).all() and np.isfinite(np.delete(vel_b, 10, axis=0)).all()


@pytest.mark.skipif(not SHARED_AV2.is_dir(), reason="../shared/data not available")
def test_shared_av2_yield():
    adapter = AV2SensorAdapter()
    counts = {}
    for item in adapter.discover(SHARED_AV2 / "sensor"):
        scenes, failures = cut_windows(adapter.load(item))
        assert failures == []
        counts[item.name] = len(scenes)
    assert len(counts) == 4 and all(19 <= c <= 21 for c in counts.values())
    assert 72 <= sum(counts.values()) <= 80  # about 76


@pytest.mark.skipif(not SHARED_AV2.is_dir(), reason="../shared/data not available")
def test_shared_motion_forecasting_scenario():
    adapter = AV2MotionForecastingAdapter()
    (item,) = adapter.discover(SHARED_AV2 / "motion_forecasting")
    rec = adapter.load(item)
    assert rec.num_steps == 110 and rec.map_location == "austin" and rec.map.num_lanes > 10
    scenes, failures = cut_windows(rec)
    assert failures == [] and len(scenes) == 9  # t0 = 1.5 s ... 5.5 s of an 11 s scenario
    assert all(len(s.agents) > 0 for s in scenes)
    assert scenes[0].ego.future_poses[-1, 0] > 5.0
