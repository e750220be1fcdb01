"""The ingest stage through the runner: counts, determinism, resume, --force, bad input."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.feather as feather
import pytest
import yaml

from fte_pipeline.cli import main as cli_main
from fte_pipeline.runner.atomic import file_sha256
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.io import read_scene_tokens, read_scenes
from fte_pipeline.sources.stage import IngestConfig, parse_sources

REPO = Path(__file__).resolve().parents[1]
SAMPLE_AV2 = REPO / "data" / "sample" / "av2"
NAN_LOG = "3bffdcff-c3a7-38b6-a0f2-64196d130958"
CORRUPT_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


AV2_ONLY = {"sources": [{"type": "av2", "root": str(SAMPLE_AV2)}]}


def _run(run_dir: Path, **kwargs):
    """Ingest of the bundled AV2 sample (the other sources' adapters are tested with their own data)."""
    options = {**AV2_ONLY, **kwargs.pop("options", {})}
    return run_stage("ingest", run_dir, options, show_progress=False, **kwargs)


def _shards(run_dir: Path) -> dict[str, str]:
    return {p.name: file_sha256(p) for p in sorted((run_dir / "ingest").glob("scenes-*.parquet"))}


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("clean") / "run"
    return run_dir, _run(run_dir)


def test_yaml_equals_config_defaults():
    on_disk = yaml.safe_load((REPO / "stages" / "ingest.yaml").read_text())
    assert on_disk == dataclasses.asdict(IngestConfig())
    assert all(f.metadata.get("help") for f in dataclasses.fields(IngestConfig))


def test_sample_ingest_counts_and_shard_names(clean_run):
    run_dir, manifest = clean_run
    assert manifest["status"] == "complete" and manifest["num_failures"] == 0
    assert manifest["summary"]["scenes_per_source"] == {"av2": 38}  # 2 logs x 19 windows
    assert list(_shards(run_dir)) == ["scenes-00000-of-00002.parquet", "scenes-00001-of-00002.parquet"]
    tokens = [t for p in sorted((run_dir / "ingest").glob("scenes-*.parquet")) for t in read_scene_tokens(p)]
    assert len(tokens) == len(set(tokens)) == 38
    scene = next(read_scenes(run_dir / "ingest" / "scenes-00000-of-00002.parquet"))
    assert scene.agents.poses.dtype == np.float64 and scene.agents.poses.ndim == 3
    assert scene.ego.command.dtype == np.int8 and scene.map.lane_successors.values.dtype == np.int64


def test_two_ingests_are_byte_identical_and_rerun_skips(clean_run, tmp_path):
    run_dir, _ = clean_run
    other = tmp_path / "other"
    _run(other)
    assert _shards(other) == _shards(run_dir)
    again = _run(other)
    assert all(e.get("skipped") for e in again["shards"].values())
    assert again["summary"]["scenes_per_source"] == {"av2": 38}


def test_resume_after_lost_shard_and_failed_task(clean_run, tmp_path, kill_ingest_task):
    run_dir, _ = clean_run
    expected = _shards(run_dir)
    resumed = tmp_path / "resumed"
    revive = kill_ingest_task(1)
    first = _run(resumed)
    assert first["status"] == "failed" and "summary" not in first
    assert list(_shards(resumed)) == ["scenes-00000-of-00002.parquet"]
    revive()
    second = _run(resumed)
    assert second["status"] == "complete"
    assert second["shards"]["scenes-00000-of-00002.parquet"].get("skipped")
    assert _shards(resumed) == expected
    # a shard deleted after the run is rebuilt, the other skipped; no duplicate or missing rows
    (resumed / "ingest" / "scenes-00001-of-00002.parquet").unlink()
    third = _run(resumed)
    assert third["shards"]["scenes-00000-of-00002.parquet"].get("skipped")
    assert not third["shards"]["scenes-00001-of-00002.parquet"].get("skipped")
    assert _shards(resumed) == expected and third["num_rows"] == 38


def test_force_redoes_every_shard(clean_run, tmp_path):
    run_dir, _ = clean_run
    forced_dir = tmp_path / "forced"
    _run(forced_dir)
    forced = _run(forced_dir, force=True)
    assert not any(e.get("skipped") for e in forced["shards"].values())
    assert _shards(forced_dir) == _shards(run_dir)


def test_logs_per_shard_replans_and_removes_stale_shards(clean_run, tmp_path):
    run_dir, _ = clean_run
    regrouped = tmp_path / "regrouped"
    _run(regrouped)
    manifest = _run(regrouped, options={"logs_per_shard": 2})
    assert list(_shards(regrouped)) == ["scenes-00000-of-00001.parquet"]
    assert manifest["num_rows"] == 38


@pytest.fixture()
def bad_sample(tmp_path) -> tuple[Path, str]:
    """The sample with a truncated annotations file, one NaN ego pose and one zero-length vehicle."""
    root = tmp_path / "bad_av2"
    shutil.copytree(SAMPLE_AV2, root)
    for p in root.rglob("*"):
        p.chmod(0o644 if p.is_file() else 0o755)
    val = root / "sensor" / "val"
    ann = val / CORRUPT_LOG / "annotations.feather"
    ann.write_bytes(ann.read_bytes()[:5000])
    poses = feather.read_table(val / NAN_LOG / "city_SE3_egovehicle.feather").to_pandas()
    boxes = feather.read_table(val / NAN_LOG / "annotations_with_ego.feather").to_pandas()
    sweeps = np.sort(boxes.timestamp_ns.unique())
    poses.loc[poses.timestamp_ns == sweeps[100], "tx_m"] = np.nan
    feather.write_feather(poses, val / NAN_LOG / "city_SE3_egovehicle.feather")
    first = boxes[(boxes.category == "REGULAR_VEHICLE") & (boxes.timestamp_ns == sweeps[0])]
    track = first.track_uuid.iloc[int(np.argmin(np.hypot(first.tx_m, first.ty_m)))]  # the car nearest the ego
    boxes.loc[boxes.track_uuid == track, "length_m"] = 0.0
    feather.write_feather(boxes, val / NAN_LOG / "annotations_with_ego.feather")
    return root, track


def test_bad_input_is_recorded_and_does_not_stop_other_scenes(clean_run, bad_sample, tmp_path):
    root, track = bad_sample
    manifest = _run(tmp_path / "bad", options={"sources": [f"av2:{root}"]})
    assert manifest["status"] == "complete"
    failures = manifest["failures"]
    corrupt = [f for f in failures if f["source"].endswith(f"{CORRUPT_LOG}/annotations.feather")]
    assert len(corrupt) == 1 and "unreadable Feather" in corrupt[0]["error"]
    nan = [f for f in failures if f["field"] == "ego_poses"]
    assert nan and all(f["scene"] and f["source"].endswith(NAN_LOG) and "step 100" in f["error"] for f in nan)
    sized = [f for f in failures if f["field"] == "agents.sizes"]
    assert sized and all(track in f["error"] and f["scene"] for f in sized)
    # the scenes without the NaN pose survive; the zero-size agent is dropped from them, not the scenes
    kept = manifest["summary"]["scenes_per_source"]["av2"]
    assert kept == 19 - len(nan) and kept > 0
    bad_shards = sorted((tmp_path / "bad" / "ingest").glob("scenes-*.parquet"))
    assert [len(read_scene_tokens(p)) for p in bad_shards] == [kept, 0]
    scenes = list(read_scenes(bad_shards[0]))
    assert {s.token for s in scenes}.isdisjoint({f["scene"] for f in nan})
    assert all(track not in set(s.agents.ids) for s in scenes)
    assert {f["scene"] for f in sized} <= {s.token for s in scenes}
    # an empty shard still has the scene column types of a full one
    import pyarrow.parquet as pq

    good = pq.read_schema(next((clean_run[0] / "ingest").glob("scenes-*.parquet")))
    assert pq.read_schema(bad_shards[1]).remove_metadata() == good.remove_metadata()


def test_sources_parsing_and_missing_root(tmp_path):
    assert [s.type for s in parse_sources([{"type": "av2", "root": "x"}, "av2_motion:y"])] == ["av2", "av2_motion"]
    with pytest.raises(ValueError, match="neither"):
        parse_sources(["no-colon"])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        _run(tmp_path / "missing", options={"sources": [f"av2:{tmp_path / 'nope'}"]})


def test_cli_prints_counts_per_source(tmp_path, capsys):
    argv = ["ingest", "--runs-root", str(tmp_path), "--run", "cli", "--no-progress", "--logs-per-shard", "2"]
    assert cli_main(argv + ["--sources", f"av2:{SAMPLE_AV2}"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out[out.index("{") :])
    assert summary["scenes_per_source"] == {"av2": 38}


def test_data_model_doc_lists_every_shard_column():
    from fte_pipeline.scene.codec import SHAPE_SUFFIX, column_names
    from fte_pipeline.scene.datatypes import Scene

    doc = (REPO / "docs" / "data-model.md").read_text()
    missing = [c for c in column_names(Scene) if not c.endswith(SHAPE_SUFFIX) and f"`{c}`" not in doc]
    assert missing == []
