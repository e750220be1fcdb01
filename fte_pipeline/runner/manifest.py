"""Stage manifests (``_manifest.json``): what a stage produced, from what, with which config.

Schema (documented in manifests/run-manifest.schema.json):
    stage, package_version, config, config_hash, status ("running" | "complete" | "failed"),
    shards: {output name: {index, status, rows, sha256, key, input_hashes, seconds, failures, artifacts, stats}},
    failures: every skipped item of every shard, num_rows, num_failures, started_at, finished_at, seconds.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

MANIFEST_NAME = "_manifest.json"


def manifest_path(stage_dir: Path) -> Path:
    return Path(stage_dir) / MANIFEST_NAME


def load_manifest(stage_dir: Path) -> dict[str, Any] | None:
    path = manifest_path(stage_dir)
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: corrupt manifest ({exc}); delete it or re-run with --force") from exc


def completed_outputs(stage_dir: Path) -> list[Path] | None:
    """Output files of a completed stage in shard order (artifacts for reduce stages), else None.

    Raises if the stage ran but some shards failed, naming them.
    """
    manifest = load_manifest(stage_dir)
    if manifest is None:
        return None
    shards = sorted(manifest.get("shards", {}).items(), key=lambda kv: kv[1]["index"])
    failed = [name for name, entry in shards if entry.get("status") != "done"]
    if manifest.get("status") != "complete" or failed:
        raise RuntimeError(
            f"stage {manifest.get('stage')!r} in {stage_dir} is not complete (status={manifest.get('status')!r}, "
            f"failed or missing shards: {failed[:5]}); re-run it first"
        )
    outputs: list[Path] = []
    for name, entry in shards:
        if entry.get("artifacts"):
            outputs.extend(Path(stage_dir) / a for a in entry["artifacts"])
        else:
            outputs.append(Path(stage_dir) / name)
    return outputs


def task_key(cfg_hash: str, input_hashes: dict[str, list[str]], version: str) -> str:
    """The key a shard entry is recorded under: its stage config hash, input content hashes and package version."""
    blob = json.dumps({"config": cfg_hash, "inputs": input_hashes, "version": version}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


class UpstreamMismatchError(RuntimeError):
    """An upstream stage's files disagree with its manifest (changed, or mixed by concurrent writers)."""


def recorded_hashes(stage_dir: Path, manifest: dict[str, Any]) -> dict[Path, str]:
    """Output file / artifact path -> the sha256 the manifest records for it (entries without one are left out).

    Also checks that every recorded shard was produced under the manifest's own config: its ``key`` must be
    :func:`task_key` of the manifest's ``config_hash``, the entry's ``input_hashes`` and ``package_version``.
    """
    stage_dir = Path(stage_dir)
    out: dict[Path, str] = {}
    for name, entry in manifest.get("shards", {}).items():
        if {"key", "input_hashes"} <= set(entry) and "config_hash" in manifest:
            expected = task_key(manifest["config_hash"], entry["input_hashes"], manifest.get("package_version", ""))
            if entry["key"] != expected:
                raise UpstreamMismatchError(
                    f"{manifest_path(stage_dir)}: shard {name} was not produced with the config the manifest names "
                    f"(config_hash {manifest['config_hash']}); re-run `fte {manifest.get('stage', stage_dir.name)} --force`"
                )
        sha = entry.get("sha256")
        if isinstance(sha, str):
            out[stage_dir / name] = sha
        elif isinstance(sha, dict):
            out.update((stage_dir / artifact, h) for artifact, h in sha.items() if isinstance(h, str))
    return out
