"""Bad input is named, never silent: missing AV2 files, NaN ego poses, timestamp jitter, one-line CLI errors.

Before: an AV2 log without ``city_SE3_egovehicle.feather`` was not discovered at all; a NaN ego position in a
ScenarioNet file dropped the whole log with ``cannot convert float NaN to integer``; 0.13 ms of timestamp
jitter sent a 10 Hz file through resampling and lost its last step; user errors printed a traceback; a
failed shard was reported as ``task 0``.
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from fte_pipeline.cli import main
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.sources.av2 import AV2SensorAdapter
from fte_pipeline.sources.scenarionet import ScenarioNetAdapter
from fte_pipeline.sources.windowing import WindowConfig, cut_windows
from export_fixtures import write_upstream
from scenarionet_fixtures import sample_scenario, with_nan_ego

REPO = Path(__file__).resolve().parents[1]
AV2_LOG = REPO / "data/sample/av2/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """scene-1077 without its raster companions (lane-union map: fast), loaded and cut."""
    path = tmp_path_factory.mktemp("clean") / "clean.pkl"
    path.write_bytes(pickle.dumps(sample_scenario()))
    rec = ScenarioNetAdapter().load(path)
    scenes, failures = cut_windows(rec, WindowConfig())
    assert failures == []
    return rec, scenes


def test_av2_log_missing_its_pose_file_is_a_named_failure(tmp_path):
    log = tmp_path / "logs" / AV2_LOG.name
    shutil.copytree(AV2_LOG, log)
    (log / "city_SE3_egovehicle.feather").unlink()
    assert AV2SensorAdapter().discover(tmp_path / "logs") == [log]
    manifest = run_stage("ingest", tmp_path / "run", {"sources": [{"type": "av2", "root": str(tmp_path / "logs")}]}, show_progress=False)
    assert manifest["status"] == "complete" and manifest["num_rows"] == 0
    (failure,) = manifest["failures"]
    assert failure["source"].endswith("city_SE3_egovehicle.feather") and failure["field"] == "city_SE3_egovehicle"


def test_nan_ego_in_scenarionet_skips_only_the_windows_touching_it(tmp_path, clean):
    rec_clean, scenes_clean = clean
    path = tmp_path / "nan_ego.pkl"
    bad_step = 100
    path.write_bytes(pickle.dumps(with_nan_ego(sample_scenario(), [bad_step])))
    rec = ScenarioNetAdapter().load(path)
    scenes, failures = cut_windows(rec, WindowConfig())
    assert 0 < len(scenes) < len(scenes_clean)
    assert len(scenes) + len(failures) == len(scenes_clean)
    for failure in failures:
        assert failure.source == str(path) and failure.scene and failure.field == "ego_poses"
        assert f"step {bad_step}" in failure.error
    # the kept windows are exactly the clean ones that do not reach the bad step
    assert {s.token for s in scenes} < {s.token for s in scenes_clean}


def test_timestamp_jitter_is_snapped_not_resampled(tmp_path, clean):
    rec_clean, scenes_clean = clean
    scenario = sample_scenario()
    ts = np.asarray(scenario["metadata"]["ts"], dtype=np.float64).copy()
    ts[50] += 1.3e-4
    ts[-1] -= 1.3e-4  # a last stamp a little early used to cost the last step
    scenario["metadata"]["ts"] = ts
    path = tmp_path / "jitter.pkl"
    path.write_bytes(pickle.dumps(scenario))
    rec = ScenarioNetAdapter().load(path)
    assert rec.num_steps == rec_clean.num_steps
    np.testing.assert_array_equal(rec.ego_poses, rec_clean.ego_poses)
    scenes, failures = cut_windows(rec, WindowConfig())
    assert failures == [] and [s.token for s in scenes] == [s.token for s in scenes_clean]


@pytest.mark.parametrize(
    "source, expected",
    [
        ("scenarionet:{tmp}/missing", "does not exist"),
        ("scenarionet:{tmp}/empty", "no raw logs found below"),
        ("kitti:{tmp}/empty", "unknown source type 'kitti'; known: av2"),
    ],
)
def test_user_errors_are_one_line(tmp_path, capsys, source, expected):
    (tmp_path / "empty").mkdir()
    code = main(["ingest", "--runs-root", str(tmp_path / "runs"), "--no-progress", "--sources", source.format(tmp=tmp_path)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("fte ingest: error: ") and expected in err and "\n" not in err and "Traceback" not in err


def test_a_failed_shard_names_its_input_file(tmp_path):
    (bad,) = write_upstream(tmp_path / "run", "score", {"scores-00000-of-00001.parquet": b"PAR1 not parquet"})
    manifest = run_stage("select", tmp_path / "run", show_progress=False)
    (entry,) = manifest["shards"].values()
    assert manifest["status"] == "failed" and entry["status"] == "failed"
    assert entry["error"].startswith(str(bad))
