"""The whole pipeline on the bundled sample with small planner settings (as `make demo`), and run comparisons."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from fte_pipeline.runner.executor import run_stage
from fte_pipeline.runner.registry import STAGES
from fte_pipeline.runner.storage import ObjectStore, is_uri

#: torch results depend on its thread count (the default 0 is the machine's cores locally, the task's CPUs on Ray):
#: one thread everywhere makes local, process-pool and Ray runs comparable byte for byte (docs/scaling.md).
FAST = {
    "train-planner": {"epochs": 3, "train_stride_s": 0.5, "d_model": 64, "num_layers": 2, "threads": 1},
    "expand": {"k": 8, "k_inter": 4, "noise_scales": [1.0], "sampler": "ddim", "threads": 1},
    "stats": {"source": "navtrain"},  # as `make demo`: the sample's 91 GT futures are below min_points
}

#: files that are no stage output: bookkeeping (manifest, lock), node-local caches, the report, and
#: training.json (it records the training's wall-clock seconds).
NOT_OUTPUTS = ("_manifest.json", "_lock.json")
NOT_OUTPUT_DIRS = ("score/cache/", "filter/vlm_cache/", "train-planner/windows/", "report/")
WALL_CLOCK_FILES = ("train-planner/training.json",)


#: ``python -c DIE_DURING_UPLOAD PREFIX K <fte args>`` runs ``fte`` and dies (exit 137, like SIGKILL) while it
#: uploads the K-th file whose name starts with PREFIX, after a part of it reached a temporary key: the state a
#: killed upload leaves behind.
DIE_DURING_UPLOAD = """
import os, sys
from fte_pipeline.runner import storage
prefix, k = sys.argv[1], int(sys.argv[2])
real_put, seen = storage.ObjectStore.put, []
def put(self, local, rel):
    if rel.rsplit("/", 1)[-1].startswith(prefix):
        seen.append(rel)
        if len(seen) == k:
            with self.fs.open_output_stream(self.key(self._tmp_key(rel))) as fh:
                fh.write(open(local, "rb").read()[:100])
            os._exit(137)
    real_put(self, local, rel)
storage.ObjectStore.put = put
from fte_pipeline.cli import main
sys.exit(main(sys.argv[3:]))
"""


def cli_flags(stage: str) -> list[str]:
    """The FAST options of ``stage`` as ``fte`` flags."""
    out = []
    for key, value in FAST.get(stage, {}).items():
        out += [f"--{key.replace('_', '-')}", *(map(str, value) if isinstance(value, list) else [str(value)])]
    return out


def run_pipeline(run: Any, stages=tuple(STAGES), options: dict[str, dict] | None = None, **kwargs) -> dict[str, dict]:
    """Runs ``stages`` in order on ``run`` (a folder or a store URI) with the FAST options (``options``: more, per
    stage); returns the manifests."""
    extra = options or {}
    return {name: run_stage(name, run, {**FAST.get(name, {}), **extra.get(name, {})}, show_progress=False, **kwargs)
            for name in stages}


def upload_tree(local: Path, uri: str) -> str:
    """Uploads every file below the folder ``local`` to the store prefix ``uri`` (same relative keys); returns ``uri``."""
    store = ObjectStore(uri)
    for path in sorted(p for p in Path(local).rglob("*") if p.is_file()):
        store.put(path, path.relative_to(local).as_posix())
    return uri


def _is_output(rel: str) -> bool:
    return rel.rsplit("/", 1)[-1] not in NOT_OUTPUTS and not rel.startswith(NOT_OUTPUT_DIRS) and rel not in WALL_CLOCK_FILES


def output_hashes(location: str | Path) -> dict[str, str]:
    """sha256 of every stage output file of a run (local folder or store URI), by path relative to the run."""
    if is_uri(location):
        store = ObjectStore(str(location))
        return {rel: store.sha256(rel) for rel in store.list_files() if _is_output(rel)}
    root = Path(location)
    files = (p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    return {rel: hashlib.sha256((root / rel).read_bytes()).hexdigest() for rel in sorted(files) if _is_output(rel)}


def recorded_hashes(manifest: dict) -> dict:
    """Shard name -> the sha256 its manifest entry records (artifacts that hold wall-clock times left out)."""
    out = {}
    for name, entry in manifest["shards"].items():
        sha = entry["sha256"]
        out[name] = {a: h for a, h in sha.items() if f"{manifest['stage']}/{a}" not in WALL_CLOCK_FILES} \
            if isinstance(sha, dict) else sha
    return out


def store_manifest(store: ObjectStore, stage: str) -> dict:
    """The manifest of ``stage`` as the store holds it."""
    return json.loads(store.read_bytes(f"{stage}/_manifest.json"))


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MotoS3:
    """A moto S3 server on a free loopback port with one bucket; ``env`` points AWS clients (pyarrow, boto3) at it."""

    BUCKET = "fte-test"

    def __init__(self) -> None:
        from moto.server import ThreadedMotoServer

        self.port = free_port()
        self.server = ThreadedMotoServer(ip_address="127.0.0.1", port=self.port, verbose=False)
        self.env = {
            "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
            "AWS_ENDPOINT_URL": f"http://127.0.0.1:{self.port}", "AWS_EC2_METADATA_DISABLED": "true",
        }

    def start(self) -> "MotoS3":
        import logging

        import boto3

        logging.getLogger("werkzeug").setLevel(logging.WARNING)  # one line per request otherwise
        self.server.start()
        boto3.client("s3", endpoint_url=self.env["AWS_ENDPOINT_URL"], region_name="us-east-1",
                     aws_access_key_id="testing", aws_secret_access_key="testing").create_bucket(Bucket=self.BUCKET)
        return self

    def stop(self) -> None:
        self.server.stop()

    def uri(self, *parts: str) -> str:
        return "/".join([f"s3://{self.BUCKET}", *parts])
