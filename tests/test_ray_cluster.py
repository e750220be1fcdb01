"""Cluster runs give the local run's bytes: a process pool, a local Ray instance with actor pools, and a two-node Ray
cluster (``ray start --head`` + one worker with its own temporary and scratch folders, joined through ``RAY_ADDRESS``)
whose run lives on S3 (moto), with a driver killed in the middle of a stage and resumed.

Every run is compared with the local run by the sha256 of every output file; the model stages must load their
model once per actor ("model loaded" log lines counted per process).
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from fte_pipeline.runner.executor import ActorOptions, run_stage
from fte_pipeline.runner.registry import STAGES
from fte_pipeline.runner.storage import ObjectStore
from pipeline_fixtures import (
    DIE_DURING_UPLOAD, MotoS3, cli_flags, free_port, output_hashes, run_pipeline, store_manifest, upload_tree,
)

ray = pytest.importorskip("ray", reason="the ray extra is not installed")
pytestmark = pytest.mark.ray

REPO = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).with_name("ray"))
LOADED = re.compile(r"model loaded: planner .* in pid (\d+)")
VLM_LOADED = re.compile(r"model loaded: VLM backend transformers in pid (\d+)")


def _short_tmp(prefix: str) -> Path:
    """A folder under /tmp with a short path (Ray's socket paths must stay under ~107 characters)."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp" if os.path.isdir("/tmp") else None))


def _model_loads(*ray_temp_dirs: Path, pattern: re.Pattern = LOADED) -> list[tuple[str, str]]:
    """(process id, log line) of every "model loaded: planner" line (or ``pattern``) in the Ray worker logs below the
    folders."""
    logs = sorted({log.resolve() for root in ray_temp_dirs for log in root.glob("session_*/logs/worker-*.err")})
    return [(m.group(1), line) for log in logs for line in log.read_text(errors="replace").splitlines()
            if (m := pattern.search(line))]  # session_latest links to the session: each file once


@pytest.fixture(scope="module")
def local_ray():
    temp = _short_tmp("fte-ray-")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _temp_dir=str(temp),
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}})
    yield temp
    ray.shutdown()
    shutil.rmtree(temp, ignore_errors=True)


def test_process_pool_run_matches_the_local_run(demo_run, tmp_path):
    local_run, _ = demo_run
    pool_run = tmp_path / "pool" / local_run.name
    run_pipeline(pool_run, workers=2)
    assert output_hashes(pool_run) == output_hashes(local_run)


def test_local_ray_run_matches_the_local_run_and_loads_models_once_per_actor(demo_run, local_ray, tmp_path):
    local_run, manifests = demo_run
    reference = output_hashes(local_run)
    ray_run = tmp_path / "ray" / local_run.name
    fte_log = logging.getLogger("fte")
    level = fte_log.level
    fte_log.setLevel(logging.INFO)  # the actors log at the driver's level
    try:
        on_ray = run_pipeline(ray_run, executor="ray", actors=ActorOptions(actors=2, cpus_per_actor=0.5))
    finally:
        fte_log.setLevel(level)
    assert all(m["status"] == "complete" for m in on_ray.values())
    assert on_ray["expand"]["actors"] == {"actors": 2, "cpus_per_actor": 0.5, "gpus_per_actor": 0.0}
    assert output_hashes(ray_run) == reference
    loads = _model_loads(local_ray)
    pids = [pid for pid, _ in loads]
    # 4 expand shards on 2 actors: the planner loaded once in each actor's process, not once per shard
    assert len(manifests["expand"]["shards"]) == 4 and 1 <= len(pids) <= 2 and len(set(pids)) == len(pids), loads
    print("\n".join(line for _, line in loads))

    # the CoT teacher on a VLM checkpoint (tiny random Qwen2.5-VL): 4 shards on 2 actors, loaded once per actor
    from fte_pipeline.vlm.tiny import build_tiny_qwen2_5_vl

    tiny = build_tiny_qwen2_5_vl(tmp_path / "tiny-vlm")
    fte_log.setLevel(logging.INFO)
    try:
        cot = run_stage("cot", ray_run, {"backend": "transformers", "max_attempts": 1, "max_tokens": 4,
                                         "backend_options": {"model": str(tiny), "device": "cpu", "batch_size": 16}},
                        executor="ray", actors=ActorOptions(actors=2, cpus_per_actor=0.5), show_progress=False)
    finally:
        fte_log.setLevel(level)
    assert cot["status"] == "complete" and len(cot["shards"]) == 4 and cot["num_rows"] > 0
    vlm = _model_loads(local_ray, pattern=VLM_LOADED)
    assert 1 <= len(vlm) <= 2 and len({pid for pid, _ in vlm}) == len(vlm), vlm
    print("\n".join(line for _, line in vlm))


@pytest.fixture
def two_node_cluster(moto_s3):
    """A head and a worker node (1 CPU each, separate temp and scratch folders) on loopback; stopped afterwards."""
    base = _short_tmp("fte-2n-")
    port = free_port()
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32),  # Ray >= 2.5x clusters require a token
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    address = f"127.0.0.1:{port}"
    common = ["--block", "--num-cpus", "1", "--node-ip-address", "127.0.0.1", "--disable-usage-stats"]
    nodes: list[subprocess.Popen] = []

    def start(name: str, args: list[str]) -> None:
        (base / name).mkdir()
        log = open(base / f"{name}.log", "w")
        nodes.append(subprocess.Popen([RAY, "start", *args, *common, "--temp-dir", str(base / name)], stdout=log,
                                      stderr=subprocess.STDOUT, env={**env, "FTE_SCRATCH": str(base / name / "scratch")},
                                      start_new_session=True))

    def wait_for(nodes_up: int) -> None:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            status = subprocess.run([RAY, "status", "--address", address], env=env, capture_output=True, text=True)
            if status.returncode == 0 and status.stdout.count("node_") >= nodes_up:
                return
            time.sleep(1)
        raise TimeoutError(f"the Ray cluster at {address} did not reach {nodes_up} nodes: {status.stdout}{status.stderr}")

    try:
        start("head", ["--head", "--port", str(port), "--include-dashboard=false"])
        wait_for(1)
        start("worker", ["--address", address])
        wait_for(2)
        yield {"address": address, "env": env, "base": base}
    finally:
        for proc in reversed(nodes):  # worker first, then head; each `ray start --block` stops its own processes
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        shutil.rmtree(base, ignore_errors=True)


def test_two_node_cluster_on_s3_with_a_killed_driver(demo_run, moto_s3, two_node_cluster):
    local_run, _ = demo_run
    cluster = two_node_cluster
    base = cluster["base"]
    env = {**cluster["env"], "RAY_ADDRESS": cluster["address"], "FTE_SCRATCH": str(base / "driver-scratch")}
    runs_root = moto_s3.uri("cluster")
    run = f"{runs_root}/{local_run.name}"
    store = ObjectStore(run)
    raw = upload_tree(REPO / "data" / "sample", moto_s3.uri("cluster-raw"))  # the raw logs come from the store too

    def fte(stage: str, *prefix: str) -> subprocess.CompletedProcess:
        sources = ["--sources", f"av2:{raw}/av2", f"scenarionet:{raw}/nuscenes"] if stage == "ingest" else []
        cmd = [*prefix, stage, "--runs-root", runs_root, "--run", local_run.name, "--no-progress", "--executor", "ray",
               "--actors", "2", *sources, *cli_flags(stage)]
        return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)

    cli = [sys.executable, "-m", "fte_pipeline.cli"]
    for stage in STAGES:
        if stage == "score":  # the driver dies while recording the second finished shard, then is resumed
            killed = fte(stage, sys.executable, "-c", DIE_DURING_UPLOAD, "_manifest", "3")
            assert killed.returncode == 137, killed.stderr[-3000:]
            manifest = store_manifest(store, stage)
            assert manifest["status"] == "running"
            assert sum(e["status"] == "done" for e in manifest["shards"].values()) == 1
            assert any(f.endswith(".tmp") for f in store.list_files(stage))  # the half-uploaded manifest
        done = fte(stage, *cli)
        assert done.returncode == 0, (stage, done.stderr[-3000:])
        print(done.stdout.splitlines()[0])
    resumed = store_manifest(store, "score")
    assert sum(bool(e.get("skipped")) for e in resumed["shards"].values()) == 1
    assert not [f for f in store.list_files() if f.endswith((".tmp", "_lock.json"))]

    reference, cluster_hashes = output_hashes(local_run), output_hashes(run)
    assert cluster_hashes == reference
    print(f"{len(cluster_hashes)} output files, sha256 equal to the local run's")
    # both nodes ran shards, each in its own scratch folder (nothing went through a shared disk)
    for node in ("head", "worker"):
        assert list((base / node / "scratch").rglob("*.parquet")), node
    # the nodes' ingest tasks pulled the raw logs from the store into their own mirrors, between them all of them
    mirrored = {p.relative_to(base / node / "scratch" / "sources" / "s3" / MotoS3.BUCKET / "cluster-raw").as_posix()
                for node in ("head", "worker") for p in (base / node / "scratch" / "sources").rglob("*") if p.is_file()}
    assert {f"av2/{p.relative_to(REPO / 'data' / 'sample' / 'av2').as_posix()}"
            for p in (REPO / "data" / "sample" / "av2" / "sensor").rglob("*") if p.is_file()} <= mirrored
    loads = _model_loads(base / "head", base / "worker")
    assert 1 <= len(loads) <= 2 and len({pid for pid, _ in loads}) == len(loads), loads
    print("\n".join(line for _, line in loads))
