"""Moving a stage's files between an object-store run and a node-local scratch copy of it.

Stages only ever see local paths. Before a task runs, its inputs are pulled into the scratch run
folder and checked against the sha256 the driver planned with; after it ran, its outputs are
pushed (temporary key, then the final key) and only then does the driver record the shard as done.
A scratch file whose content already has the expected hash is not downloaded again.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, Iterable

from fte_pipeline.runner.atomic import atomic_write_bytes, tree_sha256
from fte_pipeline.runner.manifest import MANIFEST_NAME, UpstreamMismatchError, load_manifest
from fte_pipeline.runner.registry import STAGES
from fte_pipeline.runner.stage import ShardTask
from fte_pipeline.runner.storage import ObjectStore, is_uri, scratch_run_dir


def _rel(path: Path | str, run_dir: Path) -> str | None:
    """``path`` relative to ``run_dir`` as a store path, or None when it lies outside the run (or is a URI)."""
    if is_uri(path):
        return None
    try:
        return Path(path).relative_to(run_dir).as_posix()
    except ValueError:
        return None


def _pull_tree(store: ObjectStore, rel: str, local: Path, want: str | None) -> bool:
    """Makes ``local`` hold the object (or every object below the prefix) ``rel``, unless it already hashes to ``want``.

    Returns whether it downloaded (False: the local copy already had the wanted hash).
    """
    if want is not None and local.exists() and tree_sha256(local) == want:
        return False
    if store.is_file(rel):
        if local.is_dir():
            shutil.rmtree(local)
        store.get(rel, local)
        return True
    files = store.list_files(rel)
    if not files:
        raise FileNotFoundError(f"{store.uri}/{rel}: no such object or prefix in the store")
    if local.is_file():
        local.unlink()
    shutil.rmtree(local, ignore_errors=True)
    for f in files:
        store.get(f, local / f[len(rel) + 1:])
    return True


def pull_manifests(store: ObjectStore, run_dir: Path, stages: Iterable[str]) -> None:
    """Copies each stage's manifest from the store into ``run_dir`` (and drops local ones the store lacks)."""
    for stage in stages:
        data = store.read_bytes(f"{stage}/{MANIFEST_NAME}")
        local = run_dir / stage / MANIFEST_NAME
        if data is None:
            local.unlink(missing_ok=True)
        else:
            atomic_write_bytes(local, data)


def pull_outputs(store: ObjectStore, run_dir: Path, stage: str) -> None:
    """Downloads every recorded output of ``stage`` (per its pulled manifest) that scratch lacks or holds stale."""
    manifest = load_manifest(run_dir / stage)
    for name, entry in (manifest or {}).get("shards", {}).items():
        if entry.get("status") != "done":
            continue
        sha = entry.get("sha256")
        if entry.get("artifacts"):
            for artifact in entry["artifacts"]:
                want = sha.get(artifact) if isinstance(sha, dict) else None
                _pull_tree(store, f"{stage}/{artifact}", run_dir / stage / artifact, want)
        else:
            _pull_tree(store, f"{stage}/{name}", run_dir / stage / name, sha if isinstance(sha, str) else None)


def pull_run(uri: str, stages: Iterable[str], folders: Iterable[str] = ()) -> Path:
    """This node's scratch copy of the run at ``uri`` for a command that reads it (``fte report``, ``serve-scorer``):
    every stage's manifest, the done outputs of ``stages`` and every object below the run's ``folders``; returns the
    copy's folder. Raises FileNotFoundError when the store holds no manifest of ``stages``."""
    store = ObjectStore(uri)
    run_dir = scratch_run_dir(store.uri)
    stages = list(stages)
    pull_manifests(store, run_dir, list(dict.fromkeys([*STAGES, *stages])))
    if not any((run_dir / stage / MANIFEST_NAME).is_file() for stage in stages):
        raise FileNotFoundError(f"{store.uri}: no run there (no manifest of {', '.join(stages)} in the store)")
    for stage in stages:
        pull_outputs(store, run_dir, stage)
    for folder in folders:
        store.mirror(folder, run_dir / folder)
    return run_dir


def pull_inputs(store: ObjectStore, run_dir: Path, task: ShardTask, hashes: dict[str, list[str]] | None) -> None:
    """Fetches the task's inputs that lie inside the run; raises UpstreamMismatchError if one hashes otherwise than planned."""
    for name, paths in sorted(task.inputs.items()):
        for i, path in enumerate(paths):
            rel = _rel(path, run_dir)
            if rel is None:
                continue  # a file outside the run (raw logs, a token list): read where it is
            want = hashes[name][i] if hashes else None
            if not _pull_tree(store, rel, Path(path), want) or want is None:
                continue  # already held with the planned hash, or nothing to check against
            got = tree_sha256(path)
            if got != want:
                raise UpstreamMismatchError(
                    f"{store.uri}/{rel}: content differs from what the driver planned with (sha256 {got[:12]} != "
                    f"{want[:12]}: rewritten while this stage ran); re-run the stage"
                )


def relocate(task: ShardTask, old_run: Path, new_run: Path) -> ShardTask:
    """``task`` with its in-run input paths moved from ``old_run`` to ``new_run`` (another node's scratch)."""
    inputs = {}
    for name, paths in task.inputs.items():
        inputs[name] = [new_run / rel if (rel := _rel(p, old_run)) is not None else p for p in paths]
    return ShardTask(task.index, task.num_tasks, inputs, task.output)


def push_file(store: ObjectStore, run_dir: Path, path: Path) -> None:
    """Uploads one scratch file to its place in the store."""
    store.put(path, _rel(path, run_dir) or path.name)


def push_artifacts(store: ObjectStore, run_dir: Path, stage: str, artifacts: list[str]) -> None:
    """Uploads each artifact (a file, or a folder file by file) and deletes store files a folder no longer has."""
    for artifact in artifacts:
        local = run_dir / stage / artifact
        rel = f"{stage}/{artifact}"
        if local.is_file():
            push_file(store, run_dir, local)
            continue
        keep = set()
        for f in sorted(p for p in local.rglob("*") if p.is_file()):
            push_file(store, run_dir, f)
            keep.add(f"{rel}/{f.relative_to(local).as_posix()}")
        for stale in set(store.list_files(rel)) - keep:
            store.delete(stale)


def output_done(store: ObjectStore, stage: str, name: str, entry: dict[str, Any]) -> bool:
    """Whether the store holds the output a done manifest entry records (map shard: same sha256; artifacts: present)."""
    if entry.get("artifacts"):
        return all(store.is_file(f"{stage}/{a}") or store.list_files(f"{stage}/{a}") for a in entry["artifacts"])
    return store.sha256(f"{stage}/{name}") == entry.get("sha256")


def remove_stale(store: ObjectStore, stage: str, expected: set[str], prefix: str | None) -> None:
    """Deletes temporary keys left by killed uploads, and (``prefix`` given) shards of an earlier plan."""
    for rel in store.list_files(stage):
        name = rel.rsplit("/", 1)[-1]
        if name.startswith(".") and name.endswith(".tmp"):
            store.delete(rel)
        elif prefix and "/" not in rel[len(stage) + 1:] and name.startswith(prefix) and name.endswith(".parquet") \
                and name not in expected:
            store.delete(rel)
