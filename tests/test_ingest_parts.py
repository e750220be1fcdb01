"""``ingest.parts_per_log``: each log split into P tasks; the same scenes as P = 1, in finer shards, downstream too."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from fte_pipeline.runner.atomic import file_sha256
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.io import scenes_to_table
from fte_pipeline.sources.navsim import NavsimAdapter
from fte_pipeline.sources.stage import IngestConfig, window_config
from fte_pipeline.sources.windowing import part_range

from navsim_fixtures import write_log
from scenarionet_fixtures import sample_scenario, truncated
from test_navsim import EVERY_FRAME, _write_filter

REPO = Path(__file__).resolve().parents[1]
SAMPLE = {"sources": [{"type": "av2", "root": str(REPO / "data" / "sample" / "av2")},
                      {"type": "scenarionet", "root": str(REPO / "data" / "sample" / "nuscenes")}]}
PLUGIN = {"planner": "planner_fixtures:StraightLinePlanner", "checkpoint": "6.0", "k": 4, "k_inter": 2, "sampler": "ddim"}
DOWNSTREAM = ("filter", "expand", "score", "select", "cot", "stats", "export")


def _ingest(run: Path, parts: int, sources: dict = SAMPLE) -> dict:
    return run_stage("ingest", run, {**sources, "parts_per_log": parts}, show_progress=False)


def _bytes(table) -> bytes:
    """The table as Arrow IPC bytes: equal bytes = equal values in every column (NaN included) and equal schema."""
    import pyarrow as pa

    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table.combine_chunks())
    return sink.getvalue().to_pybytes()


def _table(run: Path, stage: str = "ingest", prefix: str = "scenes"):
    """Every row of a stage's shards in shard order, as one table (empty shards contribute nothing)."""
    import pyarrow as pa

    paths = sorted((run / stage).glob(f"{prefix}-*.parquet"))
    return pa.concat_tables([pq.read_table(p) for p in paths]).combine_chunks(), paths


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("parts")
    out = {p: (root / f"p{p}", _ingest(root / f"p{p}", p)) for p in (1, 3)}
    out[25] = (root / "p25", _ingest(root / "p25", 25, {"sources": SAMPLE["sources"][:1]}))  # AV2 only: 2 x 19 windows
    return out


@pytest.mark.parametrize("n", [0, 1, 2, 5, 19, 40])
def test_part_range_covers_every_window_once_in_order(n):
    for parts in (1, 3, 7, 40):
        ranges = [part_range(n, k, parts) for k in range(parts)]
        assert [w for r in ranges for w in r] == list(range(n))
        assert all(list(r) == [w for w in range(n) if w * parts // n == k] for k, r in enumerate(ranges))
    with pytest.raises(ValueError, match="part 3"):
        part_range(5, 3, 3)


def test_three_parts_per_log_give_three_times_the_tasks_and_the_same_scenes(runs):
    (run1, m1), (run3, m3) = runs[1], runs[3]
    logs = m1["num_tasks"]
    assert logs == 4 and m3["num_tasks"] == 3 * logs  # 2 AV2 logs + 2 nuScenes logs
    assert sorted(m3["shards"]) == [f"scenes-{i:05d}-of-{3 * logs:05d}.parquet" for i in range(3 * logs)]
    t1, _ = _table(run1)
    t3, paths = _table(run3)
    assert t3.column("token").to_pylist() == t1.column("token").to_pylist()  # same scenes, same order, no duplicate
    assert len(set(t1.column("token").to_pylist())) == t1.num_rows == m1["summary"]["num_scenes"]
    assert _bytes(t3) == _bytes(t1)  # every column's values
    rows = [pq.read_metadata(p).num_rows for p in paths]
    assert all(r > 0 for r in rows) and max(rows) - min(rows) <= 1 + max(rows) // 2  # finer, roughly even
    assert m3["summary"] == m1["summary"]
    assert [m3["shards"][p.name]["stats"]["part"] for p in paths] == [[k % 3, 3] for k in range(3 * logs)]
    assert sum(e["stats"]["logs"] for e in m3["shards"].values()) == logs


def test_more_parts_than_windows_leave_empty_shards(runs):
    (run1, _), (run25, m25) = runs[1], runs[25]
    rows = [e["rows"] for e in sorted(m25["shards"].values(), key=lambda e: e["index"])]
    assert len(rows) == 50 and rows.count(0) == 12 and set(rows) == {0, 1}  # each log: 19 windows in 25 parts
    t1, _ = _table(run1)
    t1 = t1.filter(pc.equal(t1.column("source"), "av2"))
    t25, _ = _table(run25)
    assert t1.num_rows == 38 and _bytes(t25) == _bytes(t1)


def test_every_downstream_stage_runs_on_the_finer_shards_and_passes_empty_ones(tmp_path):
    """A real 8.5 s nuScenes log (4 windows) in 5 parts: shards of 1, 1, 1, 1, 0 scenes through every stage."""
    root = tmp_path / "logs"
    root.mkdir()
    (root / "short.pkl").write_bytes(pickle.dumps(truncated(sample_scenario(), 85)))
    options = {"ingest": {"sources": [f"scenarionet:{root}"], "parts_per_log": 5, "camera_windows": False},
               "expand": PLUGIN, "stats": {"allow_few_points": True}}
    run = tmp_path / "run"
    manifests = {name: run_stage(name, run, options.get(name), show_progress=False) for name in ("ingest", *DOWNSTREAM)}
    for name, manifest in manifests.items():
        assert manifest["status"] == "complete" and manifest["num_failures"] == 0, (name, manifest["failures"])
    for name in ("ingest", "filter", "expand", "score", "select", "cot"):
        shard_rows = [e["rows"] for e in sorted(manifests[name]["shards"].values(), key=lambda e: e["index"])]
        assert len(shard_rows) == 5 and [r > 0 for r in shard_rows] == [True] * 4 + [False], (name, shard_rows)
    tokens = _table(run)[0].column("token").to_pylist()
    assert len(tokens) == 4
    assert set(_table(run, "expand", "candidates")[0].column("token").to_pylist()) == set(tokens)
    rl = sum(pq.read_metadata(p).num_rows for p in (run / "export" / "rl" / "data").rglob("*.parquet"))
    assert rl == len(tokens)


def test_resume_after_lost_part_and_failed_part(runs, tmp_path, kill_ingest_task):
    run3, _ = runs[3]
    expected = {p.name: file_sha256(p) for p in sorted((run3 / "ingest").glob("scenes-*.parquet"))}
    run = tmp_path / "run"
    revive = kill_ingest_task(4)  # part 2 of the second log
    first = _ingest(run, 3)
    assert first["shards"]["scenes-00004-of-00012.parquet"]["status"] == "failed"
    revive()
    (run / "ingest" / "scenes-00007-of-00012.parquet").unlink()
    again = _ingest(run, 3)
    redone = sorted(n for n, e in again["shards"].items() if not e.get("skipped"))
    assert redone == ["scenes-00004-of-00012.parquet", "scenes-00007-of-00012.parquet"]
    assert {p.name: file_sha256(p) for p in sorted((run / "ingest").glob("scenes-*.parquet"))} == expected


def test_grouping_and_splitting_together_are_refused(tmp_path):
    with pytest.raises(ValueError, match="logs_per_shard=2.*parts_per_log=3"):
        run_stage("ingest", tmp_path / "run", {**SAMPLE, "logs_per_shard": 2, "parts_per_log": 3}, show_progress=False)
    with pytest.raises(ValueError, match="must be >= 1"):
        run_stage("ingest", tmp_path / "run", {**SAMPLE, "parts_per_log": 0}, show_progress=False)


def test_a_broken_log_is_recorded_once_not_per_part(tmp_path):
    root = tmp_path / "logs"
    shutil.copytree(REPO / "data" / "sample" / "nuscenes", root)
    (root / "scenarionet" / "broken.pkl").write_bytes(b"not a pickle")
    p1 = run_stage("ingest", tmp_path / "p1", {"sources": [f"scenarionet:{root}"]}, show_progress=False)
    p3 = run_stage("ingest", tmp_path / "p3", {"sources": [f"scenarionet:{root}"], "parts_per_log": 3},
                   show_progress=False)
    broken = [f for f in p3["failures"] if f["source"].endswith("broken.pkl")]
    assert len(broken) == 1 and p3["num_failures"] == p1["num_failures"]
    assert sorted(map(str, p3["failures"])) == sorted(map(str, p1["failures"]))
    assert p3["summary"]["num_scenes"] == p1["summary"]["num_scenes"] > 0


def test_navsim_parts_of_overlapping_windows_equal_the_whole_log(navsim_fixture, tmp_path):
    """NAVSIM windows overlap (frame_interval 1); the log map is cropped from all windows, so bytes agree."""
    from fte_pipeline.sources.navsim_log import read_log

    root = tmp_path / "logs"
    frames = read_log(navsim_fixture.logs[0])
    names = [str(x) for x in frames[9]["anns"]["gt_names"]]
    frames[9]["anns"]["gt_names"] = ["alien"] + names[1:]  # a dropped box in a frame shared by windows of two parts
    write_log(root / "log.pkl", frames)
    scene_filter = _write_filter(tmp_path / "f.yaml")
    assert "frame_interval: 1" in EVERY_FRAME

    def build(parts: int):
        cfg = IngestConfig(navsim_maps_root=str(navsim_fixture.maps_root), navsim_scene_filter=scene_filter,
                           parts_per_log=parts)
        adapter = NavsimAdapter()
        adapter.configure(cfg)
        scenes, failures = [], []
        for k in range(parts):
            s, f = adapter.build_scenes(root / "log.pkl", window_config(cfg, k))
            scenes, failures = scenes + s, failures + f
        return scenes, failures

    whole, whole_failures = build(1)
    split, split_failures = build(4)
    assert len(whole) > 8 and _bytes(scenes_to_table(split)) == _bytes(scenes_to_table(whole))
    assert sum("'alien' is not a NAVSIM class" in f.error for f in whole_failures) == 1
    assert sorted(map(str, split_failures)) == sorted(map(str, whole_failures))
