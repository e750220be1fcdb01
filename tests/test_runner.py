"""Stage runner: manifests, resume after a kill, determinism, failures, force, config layering."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fte_pipeline.runner.atomic import file_sha256
from fte_pipeline.runner.config import build_config
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.runner.manifest import completed_outputs, load_manifest

TOY = "runner_toy_stage:ToyStage"
TESTS_DIR = Path(__file__).parent


def _rows(stage_dir: Path) -> list[str]:
    ids = []
    for p in sorted(stage_dir.glob("toy-*.parquet")):
        ids += pq.read_table(p).column("id").to_pylist()
    return ids


def _hashes(stage_dir: Path) -> dict[str, str]:
    return {p.name: file_sha256(p) for p in sorted(stage_dir.glob("toy-*.parquet"))}


def test_run_writes_shards_and_manifest(tmp_path):
    m = run_stage(TOY, tmp_path / "run", show_progress=False)
    assert m["status"] == "complete"
    assert m["num_rows"] == 20 and m["num_tasks"] == 4
    on_disk = load_manifest(tmp_path / "run" / "toy")
    assert on_disk["config"]["rows_per_shard"] == 5 and len(on_disk["config_hash"]) == 16
    assert [p.name for p in completed_outputs(tmp_path / "run" / "toy")] == [f"toy-{i:05d}-of-00004.parquet" for i in range(4)]
    for entry in on_disk["shards"].values():
        assert entry["status"] == "done" and entry["rows"] == 5 and len(entry["sha256"]) == 64


def test_rerun_skips_and_config_change_redoes(tmp_path):
    run_stage(TOY, tmp_path / "run", show_progress=False)
    again = run_stage(TOY, tmp_path / "run", show_progress=False)
    assert all(e.get("skipped") for e in again["shards"].values())
    changed = run_stage(TOY, tmp_path / "run", {"rows_per_shard": 3}, show_progress=False)
    assert not any(e.get("skipped") for e in changed["shards"].values())
    assert changed["num_rows"] == 12
    forced = run_stage(TOY, tmp_path / "run", {"rows_per_shard": 3}, force=True, show_progress=False)
    assert not any(e.get("skipped") for e in forced["shards"].values())


def test_deterministic_byte_identical(tmp_path):
    run_stage(TOY, tmp_path / "a", show_progress=False)
    run_stage(TOY, tmp_path / "b", show_progress=False)
    assert _hashes(tmp_path / "a" / "toy") == _hashes(tmp_path / "b" / "toy")


def test_killed_run_resumes_without_duplicates(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS_DIR), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "fte_pipeline.cli", TOY, "--runs-root", str(tmp_path), "--run", "r", "--no-progress"]
    killed = subprocess.run(cmd, env={**env, "TOY_DIE_ON_SHARD": "2"}, capture_output=True, text=True)
    assert killed.returncode == 137
    stage_dir = tmp_path / "r" / "toy"
    assert load_manifest(stage_dir)["status"] == "running"
    assert not list(stage_dir.glob(".*.tmp"))
    # resume with the same config: tasks 0 and 1 are kept, 2 and 3 run now
    resumed = run_stage(TOY, tmp_path / "r", show_progress=False)
    assert resumed["status"] == "complete"
    skipped = sorted(e["index"] for e in resumed["shards"].values() if e.get("skipped"))
    assert skipped == [0, 1]
    ids = _rows(stage_dir)
    assert len(ids) == len(set(ids)) == 20
    run_stage(TOY, tmp_path / "clean", show_progress=False)
    assert _hashes(stage_dir) == _hashes(tmp_path / "clean" / "toy")


def test_failed_shard_is_recorded_and_others_complete(tmp_path):
    m = run_stage(TOY, tmp_path / "run", {"raise_on_shard": 1}, show_progress=False)
    assert m["status"] == "failed"
    failed = [e for e in m["shards"].values() if e["status"] == "failed"]
    assert len(failed) == 1 and "toy failure in task 1" in failed[0]["error"]
    assert len(_rows(tmp_path / "run" / "toy")) == 15
    with pytest.raises(RuntimeError, match="not complete"):
        completed_outputs(tmp_path / "run" / "toy")
    fixed = run_stage(TOY, tmp_path / "run", show_progress=False)
    assert fixed["status"] == "complete" and len(_rows(tmp_path / "run" / "toy")) == 20


def test_bad_items_are_recorded_not_dropped_silently(tmp_path):
    m = run_stage(TOY, tmp_path / "run", {"bad_row": 2}, show_progress=False)
    assert m["status"] == "complete" and m["num_rows"] == 16 and m["num_failures"] == 4
    f = m["failures"][0]
    assert f["source"].startswith("toy-input-") and f["scene"].endswith("-2") and f["field"] == "value"
    assert "NaN" in f["error"]


def test_parallel_workers_match_sequential(tmp_path):
    run_stage(TOY, tmp_path / "seq", show_progress=False)
    run_stage(TOY, tmp_path / "par", workers=2, show_progress=False)
    assert _hashes(tmp_path / "seq" / "toy") == _hashes(tmp_path / "par" / "toy")


def test_stale_shards_of_an_old_plan_are_removed(tmp_path):
    run_stage(TOY, tmp_path / "run", show_progress=False)
    run_stage(TOY, tmp_path / "run", {"num_shards": 2}, show_progress=False)
    assert sorted(p.name for p in (tmp_path / "run" / "toy").glob("toy-*.parquet")) == [
        "toy-00000-of-00002.parquet",
        "toy-00001-of-00002.parquet",
    ]


def test_config_rejects_unknown_and_bad_values():
    from runner_toy_stage import ToyConfig

    with pytest.raises(KeyError, match="no option 'rows'"):
        build_config(ToyConfig, "toy", {"rows": 3})
    with pytest.raises(ValueError, match="expected int"):
        build_config(ToyConfig, "toy", {"rows_per_shard": "many"})
    assert build_config(ToyConfig, "toy", {"rows-per-shard": "7"}).rows_per_shard == 7


def test_ray_executor_matches_local(tmp_path):
    pytest.importorskip("ray")
    run_stage(TOY, tmp_path / "local", show_progress=False)
    m = run_stage(TOY, tmp_path / "ray", executor="ray", show_progress=False)
    assert m["status"] == "complete"
    assert _hashes(tmp_path / "local" / "toy") == _hashes(tmp_path / "ray" / "toy")


def test_manifest_matches_published_schema(tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((TESTS_DIR.parent / "manifests" / "run-manifest.schema.json").read_text())
    run_stage(TOY, tmp_path / "run", {"bad_row": 1}, show_progress=False)
    run_stage(TOY, tmp_path / "run", show_progress=False)  # a resumed manifest with skipped shards
    jsonschema.validate(load_manifest(tmp_path / "run" / "toy"), schema)
    run_stage(TOY, tmp_path / "bad", {"raise_on_shard": 0}, show_progress=False)
    jsonschema.validate(load_manifest(tmp_path / "bad" / "toy"), schema)
