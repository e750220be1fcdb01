"""Raw logs on an object store: ``fte ingest --sources av2:s3://… scenarionet:s3://… navsim:s3://…`` on moto.

A part of ../shared/data (AV2 logs, ScenarioNet nuScenes scenarios with their rasters and camera folder, one bad log
of each) is laid out in a local folder and uploaded with the same keys; the store ingest must give the local run's
shard bytes and the same failure records (naming object URIs instead of paths), plan without downloading a log,
skip unchanged logs on a re-run and re-read exactly the log whose object changed. The whole chain on store sources
(ingest through export, killed and resumed) is in tests/test_object_store.py.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from fte_pipeline.runner.executor import run_stage
from fte_pipeline.runner.stage import RunContext
from fte_pipeline.runner.storage import ObjectStore, uri_fingerprint
from fte_pipeline.runner.config import build_config
from fte_pipeline.sources.stage import IngestConfig, IngestStage
from fte_pipeline.sources.store_mirror import SourceMirror
from pipeline_fixtures import upload_tree

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
AV2_LOGS = ("3b3570b4-7b0b-3268-a571-b0889dbf40b6", "adcf7d18-0510-35b0-a2fa-b4cea13a6d76")
SCENARIOS = ("sd_nuscenes_v1.0-mini_scene-0061.pkl", "sd_nuscenes_v1.0-mini_scene-0757.pkl")  # 0061: with camera
BAD_LOG = "00000000-bad-log"
BAD_SCENARIO = "sd_nuscenes_v1.0-mini_scene-9999.pkl"

pytestmark = pytest.mark.skipif(not SHARED.is_dir(), reason="needs ../shared/data")


def _copy(src: Path, dst: Path) -> None:
    for path in sorted(p for p in src.rglob("*") if p.is_file()) if src.is_dir() else [src]:
        target = dst / path.relative_to(src) if src.is_dir() else dst
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, target)


@pytest.fixture(scope="module")
def raw_tree(tmp_path_factory) -> Path:
    """``data/`` as in ../shared (two AV2 logs, two scenarios, maps, camera folder) plus one broken log of each source."""
    root = tmp_path_factory.mktemp("raw") / "data"
    for log in AV2_LOGS:
        _copy(SHARED / "av2" / "sensor" / "val" / log, root / "av2" / "sensor" / "val" / log)
    _copy(SHARED / "av2" / "sensor" / "val" / AV2_LOGS[0], root / "av2" / "sensor" / "val" / BAD_LOG)
    (root / "av2" / "sensor" / "val" / BAD_LOG / "annotations.feather").write_bytes(b"ARROW1 truncated")
    for name in SCENARIOS:
        _copy(SHARED / "nuscenes_mini_scenarionet" / name, root / "nuscenes_mini_scenarionet" / name)
    (root / "nuscenes_mini_scenarionet" / BAD_SCENARIO).write_bytes(b"\x80\x04 not a pickle")
    _copy(SHARED / "nuscenes_maps", root / "nuscenes_maps")
    _copy(SHARED / "nuscenes_cam_front", root / "nuscenes_cam_front")
    return root


def _sources(root: str) -> list[str]:
    return [f"av2:{root}/av2/sensor/val", f"scenarionet:{root}/nuscenes_mini_scenarionet"]


def _shards(manifest: dict) -> dict[str, str]:
    return {name: entry["sha256"] for name, entry in manifest["shards"].items()}


def test_store_sources_ingest_like_local(raw_tree, moto_s3, tmp_path, monkeypatch):
    monkeypatch.setenv("FTE_SCRATCH", str(tmp_path / "scratch"))
    raw = upload_tree(raw_tree, moto_s3.uri("shared-data"))
    options = {"sources": _sources(raw)}

    # planning lists the store: every log becomes a task, and nothing is downloaded
    reads = []
    for name in ("get", "read_bytes", "sha256"):
        real = getattr(ObjectStore, name)
        monkeypatch.setattr(ObjectStore, name, lambda self, *a, _real=real, _n=name: reads.append((_n, a)) or _real(self, *a))
    config = build_config(IngestConfig, "ingest", None, options)
    tasks = IngestStage().plan(config, RunContext(tmp_path / "plan", "ingest"))
    items = [str(i) for t in tasks for i in next(iter(t.inputs.values()))]
    assert items == [f"{raw}/av2/sensor/val/{BAD_LOG}", *(f"{raw}/av2/sensor/val/{log}" for log in AV2_LOGS),
                     *(f"{raw}/nuscenes_mini_scenarionet/{n}" for n in (*SCENARIOS, BAD_SCENARIO))]
    assert len({uri_fingerprint(i, {}) for i in items}) == len(items)
    assert reads == [] and not (tmp_path / "scratch" / "sources").exists()
    monkeypatch.undo()
    monkeypatch.setenv("FTE_SCRATCH", str(tmp_path / "scratch"))

    local = run_stage("ingest", tmp_path / "local", {"sources": _sources(str(raw_tree))}, show_progress=False)
    on_store = run_stage("ingest", moto_s3.uri("runs", "sources"), options, show_progress=False)
    assert local["num_rows"] == on_store["num_rows"] > 0
    assert _shards(on_store) == _shards(local)
    # the same failures, naming the objects instead of the files
    assert {f["source"] for f in local["failures"]} == {
        str(raw_tree / "av2" / "sensor" / "val" / BAD_LOG / "annotations.feather"),
        str(raw_tree / "nuscenes_mini_scenarionet" / BAD_SCENARIO)}
    as_uris = [{k: v.replace(str(raw_tree), raw) if isinstance(v, str) else v for k, v in f.items()} for f in local["failures"]]
    assert on_store["failures"] == as_uris
    # each task pulled only its logs and their companions (rasters, camera folder) into the node's mirror
    mirror = SourceMirror(raw)
    pulled = sorted(p.relative_to(mirror.local("shared-data")).as_posix() for p in mirror.local("shared-data").rglob("*") if p.is_file())
    assert pulled == sorted(p.relative_to(raw_tree).as_posix() for p in raw_tree.rglob("*")
                            if p.is_file() and not p.name.startswith("LICENSE"))  # a licence file is read by no log

    # a re-run skips every log; a log whose object changed (and only it) is read again
    assert all(e.get("skipped") for e in run_stage("ingest", moto_s3.uri("runs", "sources"), options, show_progress=False)["shards"].values())
    ObjectStore(raw).put_bytes(f"av2/sensor/val/{BAD_LOG}/annotations.feather", b"ARROW1 truncated again")
    again = run_stage("ingest", moto_s3.uri("runs", "sources"), options, show_progress=False)
    assert [e["index"] for e in again["shards"].values() if not e.get("skipped")] == [0]
    assert again["failures"][0]["source"] == f"{raw}/av2/sensor/val/{BAD_LOG}/annotations.feather"

    # a mirror file that no longer matches the store (size and MD5 ETag) is downloaded again
    key = f"shared-data/nuscenes_mini_scenarionet/{SCENARIOS[0]}"
    mirror.local(key).write_bytes(b"\0" * mirror.local(key).stat().st_size)
    mirror.pull(mirror.files_below(key))
    assert mirror.local(key).read_bytes() == (raw_tree / "nuscenes_mini_scenarionet" / SCENARIOS[0]).read_bytes()
    # an object rewritten or deleted since it was listed is an error (it fails the task), never a silent part
    size = mirror.local(key).stat().st_size
    with pytest.raises(ValueError, match="rewritten while this run read it"):
        mirror.store.fetch(key, tmp_path / "elsewhere.pkl", size, "0" * 32)
    assert not (tmp_path / "elsewhere.pkl").exists()
    with pytest.raises(FileNotFoundError, match="gone from the store"):
        mirror.store.fetch("shared-data/deleted.pkl", tmp_path / "deleted.pkl", 1, "")


def test_navsim_logs_and_maps_on_the_store(navsim_fixture, moto_s3, tmp_path, monkeypatch):
    monkeypatch.setenv("FTE_SCRATCH", str(tmp_path / "scratch"))
    fixture = navsim_fixture
    raw = upload_tree(fixture.root, moto_s3.uri("navsim"))
    rel = fixture.log_dir.relative_to(fixture.root).as_posix()
    local = run_stage("ingest", tmp_path / "local", {"sources": [f"navsim:{fixture.log_dir}"],
                                                     "navsim_maps_root": str(fixture.maps_root)}, show_progress=False)
    on_store = run_stage("ingest", moto_s3.uri("runs", "navsim"), {"sources": [f"navsim:{raw}/{rel}"],
                                                                   "navsim_maps_root": f"{raw}/maps"}, show_progress=False)
    assert local["num_rows"] == on_store["num_rows"] > 0 and _shards(on_store) == _shards(local)
    assert on_store["failures"] == [{k: v.replace(str(fixture.root), raw) if isinstance(v, str) else v for k, v in f.items()}
                                    for f in local["failures"]]
    # the mirror holds the logs, their camera images and the maps of the logs' locations, nothing else
    mirror = SourceMirror(raw)
    pulled = {p.relative_to(mirror.local("navsim")).parts[0] for p in mirror.local("navsim").rglob("*") if p.is_file()}
    assert pulled <= {"openscene", "maps"}
    assert any(mirror.local("navsim").rglob("CAM_F0/*.jpg")) == any(fixture.sensor_root.rglob("CAM_F0/*.jpg"))


def test_a_task_opens_one_mirror_per_bucket(raw_tree, moto_s3, tmp_path, monkeypatch):
    """Logs of one bucket share a task's mirror (one store client), whichever prefix they sit under."""
    from fte_pipeline.sources.store_mirror import Mirrors

    monkeypatch.setenv("FTE_SCRATCH", str(tmp_path / "scratch"))
    raw = upload_tree(raw_tree, moto_s3.uri("shared-data"))
    mirrors = Mirrors()
    first = mirrors(f"{raw}/av2/sensor/val/{AV2_LOGS[0]}")
    assert mirrors(f"{raw}/nuscenes_mini_scenarionet/{SCENARIOS[0]}") is first
    other = mirrors("s3://another-bucket/logs")
    assert other is not first and other.base == "s3://another-bucket" and mirrors("s3://another-bucket/x") is other
    built = []
    real = SourceMirror.__init__
    monkeypatch.setattr(SourceMirror, "__init__", lambda self, uri: built.append(uri) or real(self, uri))
    config = build_config(IngestConfig, "ingest", None, {"sources": _sources(raw), "logs_per_shard": 4})
    stage = IngestStage()
    tasks = stage.plan(config, RunContext(tmp_path / "plan", "ingest"))
    assert max(len(next(iter(t.inputs.values()))) for t in tasks) == 3  # every log of a source in one task
    built.clear()
    rows = sum(stage.run_shard(task, config, RunContext(tmp_path / "run", "ingest")).table.num_rows for task in tasks)
    assert rows > 0 and len(built) == len(tasks)
