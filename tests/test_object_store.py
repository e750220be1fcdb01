"""Runs on an object store: the demo pipeline with ``--runs-root s3://…`` against a real S3 API on loopback (moto).

The store run reads its raw logs from the store too (the bundled sample uploaded, ``--sources av2:s3://…``). It is
killed in the middle of a stage (while an output is half uploaded) and resumed; its shards must be byte-identical
to the local run's, with no shard done twice and no temporary object taken for an output.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fte_pipeline.runner.executor import run_stage
from fte_pipeline.runner.lock import StageLockedError, read_store_lock, store_lock
from fte_pipeline.runner.registry import STAGES
from fte_pipeline.runner.storage import ObjectStore, join_uri
from pipeline_fixtures import (
    DIE_DURING_UPLOAD, FAST, cli_flags, output_hashes, recorded_hashes, run_pipeline, store_manifest, upload_tree,
)

REPO = Path(__file__).resolve().parents[1]


def test_store_primitives(moto_s3, tmp_path):
    store = ObjectStore(moto_s3.uri("prims"))
    local = tmp_path / "a.bin"
    local.write_bytes(b"x" * 3_000_000)
    store.put(local, "s/a.bin")
    assert store.list_files() == ["s/a.bin"] and store.size("s/a.bin") == 3_000_000
    store.get("s/a.bin", tmp_path / "back" / "a.bin")
    assert (tmp_path / "back" / "a.bin").read_bytes() == local.read_bytes()
    assert store.read_bytes("s/missing") is None and store.sha256("s/missing") is None
    # exactly one of two creators of the same object wins (S3 conditional PUT)
    assert store.create_exclusive("s/_lock.json", b"first") and not store.create_exclusive("s/_lock.json", b"second")
    assert store.read_bytes("s/_lock.json") == b"first"
    assert join_uri("s3://b/runs/", "demo") == "s3://b/runs/demo"


def test_local_store_lists_one_object_a_prefix_and_a_missing_path(tmp_path):
    """A ``file://`` store: a path naming one object lists that object (it used to raise NotADirectoryError)."""
    (tmp_path / "s" / "d").mkdir(parents=True)
    (tmp_path / "s" / "a.bin").write_bytes(b"abc")
    (tmp_path / "s" / "d" / "b.bin").write_bytes(b"de")
    store = ObjectStore(tmp_path.as_uri())
    assert store.list_files("s/a.bin") == ["s/a.bin"] and store.listing("s/a.bin")[1] == []
    assert store.list_files() == store.list_files("s") == ["s/a.bin", "s/d/b.bin"] and store.list_files("nope") == []
    files, dirs = store.listing("s", recursive=False)
    assert list(files) == ["s/a.bin"] and files["s/a.bin"][0] == 3 and dirs == ["s/d"]


def test_a_live_writer_locks_the_stage(moto_s3, tmp_path, monkeypatch):
    monkeypatch.setenv("FTE_SCRATCH", str(tmp_path / "scratch"))
    run = moto_s3.uri("locked")
    store = ObjectStore(run)
    with store_lock(store, "ingest", "a test holding the lock"):
        assert read_store_lock(store, "ingest")["pid"] == os.getpid()
        with pytest.raises(StageLockedError, match="being written by another run"):
            run_stage("ingest", run, show_progress=False)
    assert read_store_lock(store, "ingest") is None


@pytest.mark.parametrize("conditional_delete", [True, False], ids=["s3-if-match", "read-compare-delete"])
def test_lock_release_is_fenced_by_the_lock_version(moto_s3, monkeypatch, caplog, conditional_delete):
    """Of two runs taking over one stale lock only one wins, and a holder whose lock was taken over meanwhile never
    deletes the new holder's lock (S3: deletes conditional on the ETag; without boto3: read, compare, delete)."""
    import json
    import socket
    import time

    if not conditional_delete:
        monkeypatch.setattr(ObjectStore, "_s3_client", lambda self: None)
    store = ObjectStore(moto_s3.uri(f"fenced-{conditional_delete}"))
    rel = "score/_lock.json"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = {"pid": int(dead.stdout), "host": socket.gethostname(), "time": time.time(), "since": "-", "command": "dead"}
    stale_tag = store.create_exclusive(rel, json.dumps(stale).encode())
    assert stale_tag and store.create_exclusive(rel, b"{}") is None
    with store_lock(store, "score", "the run that took over"):
        mine = store.read_tagged(rel)
        assert json.loads(mine[0])["pid"] == os.getpid() and mine[1] != stale_tag
        # a second run that judged the same stale version removes nothing: the lock is now another version
        assert not store.delete_if_match(rel, stale_tag) and store.read_tagged(rel) == mine
        # this run is presumed dead and a third run takes its lock over while it still runs
        assert store.delete_if_match(rel, mine[1])
        third = store.create_exclusive(rel, json.dumps({**stale, "command": "third"}).encode())
    assert read_store_lock(store, "score")["command"] == "third" and store.read_tagged(rel)[1] == third
    assert "taken over by another run while this one held it" in caplog.text
    assert store.delete_if_match(rel, third) and read_store_lock(store, "score") is None


def test_killed_store_run_resumes_byte_identical_to_the_local_run(demo_run, moto_s3, tmp_path, monkeypatch):
    local_run, local_manifests = demo_run
    scratch = tmp_path / "scratch"
    monkeypatch.setenv("FTE_SCRATCH", str(scratch))
    run = moto_s3.uri("runs", local_run.name)  # same run name: the export's dataset card names the run
    store = ObjectStore(run)
    raw = upload_tree(REPO / "data" / "sample", moto_s3.uri("raw-sample"))  # the local run's sources, on the store
    on_store = {"ingest": {"sources": [f"av2:{raw}/av2", f"scenarionet:{raw}/nuscenes"]}}
    stages = list(STAGES)
    cut = stages.index("score")
    before = run_pipeline(run, stages[:cut], on_store)
    assert before["ingest"]["num_rows"] == local_manifests["ingest"]["num_rows"] and not before["ingest"]["failures"]

    # the score stage dies while its third shard is half uploaded
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-c", DIE_DURING_UPLOAD, "scores-", "3", "score", "--runs-root", moto_s3.uri("runs"),
           "--run", local_run.name, "--no-progress", *cli_flags("score")]
    killed = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert killed.returncode == 137, killed.stderr[-2000:]
    manifest = store_manifest(store, "score")
    assert manifest["status"] == "running"
    done = sorted(e["index"] for e in manifest["shards"].values() if e["status"] == "done")
    assert done == [0, 1]
    files = store.list_files("score")
    assert any(f.rsplit("/", 1)[-1].startswith(".scores-00002") and f.endswith(".tmp") for f in files)
    assert "score/scores-00002-of-00004.parquet" not in files  # the half-written object is not at the final key
    assert read_store_lock(store, "score")["pid"] != os.getpid()  # the dead writer's lock is still there

    resumed = run_stage("score", run, FAST.get("score"), show_progress=False)  # takes over the stale lock
    assert resumed["status"] == "complete"
    assert sorted(e["index"] for e in resumed["shards"].values() if e.get("skipped")) == [0, 1]
    assert not [f for f in store.list_files("score") if f.endswith(".tmp")] and read_store_lock(store, "score") is None
    ids = [i for n in sorted(resumed["shards"]) for i in
           pq.read_table(store.fs.open_input_file(store.key(f"score/{n}")), columns=["candidate_id"]).column(0).to_pylist()]
    assert len(ids) == len(set(ids)) == local_manifests["score"]["num_rows"]

    store_manifests = {**before, "score": resumed, **run_pipeline(run, stages[cut + 1:])}
    for name in stages:
        assert store_manifests[name]["status"] == "complete", name
        assert store_manifests[name]["num_rows"] == local_manifests[name]["num_rows"], name
    local_hashes, store_hashes = output_hashes(local_run), output_hashes(run)
    assert len(store_hashes) > 30 and store_hashes == local_hashes
    # the store's manifests record the same shard hashes as the local ones
    for name in stages:
        assert recorded_hashes(store_manifest(store, name)) == recorded_hashes(local_manifests[name]), name

    # a second pass over the store run skips every shard
    again = run_pipeline(run, options=on_store)
    assert all(e.get("skipped") for m in again.values() for e in m["shards"].values())


def test_report_and_scorer_server_read_a_store_run(demo_run, moto_s3, tmp_path, monkeypatch):
    """``fte report`` and ``fte serve-scorer`` with ``--runs-root s3://…``: the demo run uploaded to the store (every
    manifest, the shards the two read, two scene-cache entries) gives the local run's summary and scores."""
    import json
    import socket
    import time
    import urllib.request

    from fte_pipeline.runner.report import READ_STAGES, collect_summary
    from fte_pipeline.scene.io import read_scene_tokens
    from fte_pipeline.scoring import scene_cache
    from fte_pipeline.scoring.server import SceneStore, ScoringService, scene_shards

    local_run, _ = demo_run
    scratch = tmp_path / "scratch"
    monkeypatch.setenv("FTE_SCRATCH", str(scratch))
    run = moto_s3.uri("served", local_run.name)
    store = ObjectStore(run)
    for path in sorted(p for p in local_run.rglob("*") if p.is_file()):
        rel = path.relative_to(local_run).as_posix()
        if path.name == "_manifest.json" or (rel.split("/")[0] in READ_STAGES and "/cache/" not in rel and "/" in rel):
            store.put(path, rel)
    tokens = sorted(read_scene_tokens(scene_shards(local_run)[0]))[:3]
    for token in tokens[:2]:
        entry = scene_cache.cache_path(local_run / "score" / "cache", token)
        store.put(entry, entry.relative_to(local_run).as_posix())

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    fte = [sys.executable, "-m", "fte_pipeline.cli"]
    report = subprocess.run([*fte, "report", "--runs-root", moto_s3.uri("served"), "--run", local_run.name],
                            env=env, capture_output=True, text=True, timeout=300)
    assert report.returncode == 0, report.stderr[-2000:]
    assert f"report: {run}/report/report.md" in report.stdout
    assert json.loads(store.read_bytes("report/summary.json")) == json.loads(json.dumps(collect_summary(local_run)))
    assert store.is_file("report/report.md") and store.is_file("report/pdms_hist.png")

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([*fte, "serve-scorer", "--runs-root", moto_s3.uri("served"), "--run", local_run.name,
                               "--port", str(port), "--workers", "1", "--log-level", "WARNING"], env=env)
    try:
        deadline = time.time() + 120
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=5).read()
                break
            except OSError:
                assert server.poll() is None and time.time() < deadline, "server did not come up"
                time.sleep(0.2)
        local = ScoringService(SceneStore(scene_shards(local_run)), cache_dir=local_run / "score" / "cache")
        poses = [[1.0 * k, 0.05 * k, 0.0] for k in range(1, 9)]
        for token in tokens:  # two answered from the pulled scene cache, one built from the pulled scenes
            body = json.dumps({"token": token, "poses": poses}).encode()
            request = urllib.request.Request(f"http://127.0.0.1:{port}/score", data=body, headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(request, timeout=60) as response:
                assert response.read() == local.score(body, group=False), token
    finally:
        server.terminate()
        assert server.wait(timeout=20) in (0, -15)
    cached = sorted(p.name for p in scratch.rglob("score/cache/*") if p.is_file())
    assert cached == sorted(scene_cache.cache_path(local_run, t).name for t in tokens[:2])
