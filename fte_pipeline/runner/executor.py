"""Runs a stage: plan tasks, skip what is done, execute the rest, keep the manifest current.

Executors: ``local`` (in-process, or a process pool with ``workers > 1``) and ``ray`` (one Ray
task per shard; needs the ``ray`` extra). Every executor writes each output atomically in the
worker and the driver rewrites the manifest atomically after every finished task, so a run
killed at any point resumes without duplicate or missing rows.

A run folder may be an object-store URI (``s3://bucket/runs/demo``, :mod:`fte_pipeline.runner.storage`):
then the driver and every worker work in a node-local scratch copy, a task pulls its inputs and
pushes its outputs (:mod:`fte_pipeline.runner.remote`), and the manifest and lock live in the store.
"""

from __future__ import annotations

import logging
import multiprocessing
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from fte_pipeline import __version__
from fte_pipeline.runner.atomic import atomic_write_json, atomic_write_parquet, file_sha256, tree_sha256
from fte_pipeline.runner.config import build_config, config_hash
from fte_pipeline.runner import remote
from fte_pipeline.runner.lock import holder_alive, read_lock, read_store_lock, stage_lock, store_lock, StageLockedError
from fte_pipeline.runner.manifest import (
    MANIFEST_NAME, UpstreamMismatchError, load_manifest, manifest_path, recorded_hashes, task_key,
)
from fte_pipeline.runner.registry import STAGES, load_stage
from fte_pipeline.runner.storage import ObjectStore, is_uri, scratch_run_dir, uri_fingerprint
from fte_pipeline.runner.stage import RunContext, ShardTask, Stage, config_to_dict

log = logging.getLogger("fte.runner")


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _input_hashes(task: ShardTask, cache: dict[Path | str, str], stores: dict[str, ObjectStore]) -> dict[str, list[str]]:
    """Per input name, the sha256 of each input file (folder: its tree); an object-store input (a URI, e.g. a raw
    log read by ingest) by its listing's fingerprint (sizes and ETags, nothing downloaded)."""
    out = {}
    for name, paths in sorted(task.inputs.items()):
        hashes = []
        for p in paths:
            p = str(p) if is_uri(p) else Path(p)
            if p not in cache:
                cache[p] = uri_fingerprint(p, stores) if isinstance(p, str) else tree_sha256(p)
            hashes.append(cache[p])
        out[name] = hashes
    return out


def _entry_name(stage: Stage, task: ShardTask) -> str:
    return task.output or f"task-{task.index:05d}-of-{task.num_tasks:05d}"


def task_inputs(task: ShardTask, limit: int = 3) -> str:
    """The input files of ``task`` for messages: ``"a.parquet, b.parquet"`` (at most ``limit``, then a count)."""
    paths = [str(p) for name in sorted(task.inputs) for p in task.inputs[name]]
    more = f" and {len(paths) - limit} more" if len(paths) > limit else ""
    return ", ".join(paths[:limit]) + more if paths else "no input files"


def _manifest_stages(stage: Stage) -> list[str]:
    """Stages whose manifests a task may read: every registered stage plus this one's inputs (plug-ins)."""
    return list(dict.fromkeys([*STAGES, *stage.inputs, *stage.optional_inputs]))


def execute_task(
    stage_name: str, task: ShardTask, config: Any, ctx: RunContext, input_hashes: dict[str, list[str]] | None = None
) -> dict[str, Any]:
    """Runs one task in the current process and writes its output; returns its manifest entry.

    For a run on an object store (``ctx.store``) the task works in this node's scratch copy: it pulls its inputs
    (checked against ``input_hashes``, the hashes the driver planned with) and pushes its outputs before returning.
    """
    stage = load_stage(stage_name)()
    start = time.perf_counter()
    store = ObjectStore(ctx.store) if ctx.store else None
    try:
        if store is not None:
            here = scratch_run_dir(ctx.store)
            task, ctx = remote.relocate(task, ctx.run_dir, here), replace(ctx, run_dir=here)
            remote.pull_manifests(store, here, _manifest_stages(stage))
            remote.pull_inputs(store, here, task, input_hashes)
        result = stage.run_shard(task, config, ctx)
    except Exception as exc:  # a whole shard failed: record it, let the other shards go on
        return {
            "index": task.index,
            "status": "failed",
            "error": f"{task_inputs(task)}: {type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(limit=8),
            "seconds": round(time.perf_counter() - start, 3),
            "failures": [],
        }
    entry: dict[str, Any] = {
        "index": task.index,
        "status": "done",
        "failures": [asdict(f) for f in result.failures],
        "artifacts": list(result.artifacts),
        "stats": result.stats,
    }
    if stage.kind == "map":
        if result.table is None:
            raise RuntimeError(f"stage {stage_name!r} task {task.index} returned no table")
        path = ctx.stage_dir / task.output
        atomic_write_parquet(path, result.table)
        entry["rows"] = result.table.num_rows
        entry["sha256"] = file_sha256(path)
        if store is not None:
            remote.push_file(store, ctx.run_dir, path)
    else:
        entry["rows"] = int(result.stats.get("rows", 0))
        entry["sha256"] = {a: tree_sha256(ctx.stage_dir / a) for a in result.artifacts}
        if store is not None:
            remote.push_artifacts(store, ctx.run_dir, ctx.stage, list(result.artifacts))
    entry["seconds"] = round(time.perf_counter() - start, 3)
    return entry


def _is_done(entry: dict[str, Any] | None, key: str, stage_dir: Path, name: str, store: ObjectStore | None) -> bool:
    if not entry or entry.get("status") != "done" or entry.get("key") != key:
        return False
    if store is not None:
        return remote.output_done(store, stage_dir.name, name, entry)
    if entry.get("artifacts"):
        return all((stage_dir / a).exists() for a in entry["artifacts"])
    path = stage_dir / name
    return path.exists() and file_sha256(path) == entry.get("sha256")


def _run_tasks(
    stage: Stage, stage_name: str, tasks: list[ShardTask], config: Any, ctx: RunContext, executor: str, workers: int,
    hashes: dict[int, dict[str, list[str]]], actors: ActorOptions,
) -> Iterator[tuple[ShardTask, dict[str, Any]]]:
    if executor == "ray":
        from fte_pipeline.runner.ray_executor import run_tasks_on_ray

        pool = actors.actors if stage.holds_model else 0
        yield from run_tasks_on_ray(stage_name, tasks, config, ctx, hashes, actors=pool,
                                    cpus_per_actor=actors.cpus_per_actor, gpus_per_actor=actors.gpus_per_actor)
    elif workers > 1 and len(tasks) > 1:
        # spawned, not forked: a fork of a process whose torch / object-store threads already ran can hang
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(execute_task, stage_name, t, config, ctx, hashes[t.index]): t for t in tasks}
            for fut in as_completed(futures):
                yield futures[fut], fut.result()
    else:
        for t in tasks:
            yield t, execute_task(stage_name, t, config, ctx, hashes[t.index])


@dataclass(frozen=True)
class ActorOptions:
    """Ray actor pool of the stages that hold a model: pool size (0 = plain Ray tasks) and resources per actor."""

    actors: int = 0
    cpus_per_actor: float = 1.0
    gpus_per_actor: float = 0.0


def run_stage(
    stage_name: str,
    run_dir: str | Path,
    options: dict[str, Any] | None = None,
    config_file_options: dict[str, Any] | None = None,
    *,
    force: bool = False,
    workers: int = 1,
    executor: str = "local",
    seed: int = 0,
    device: str = "cpu",
    show_progress: bool = True,
    actors: ActorOptions = ActorOptions(),
) -> dict[str, Any]:
    """Runs (or resumes) one stage of a run and returns its manifest.

    Args:
        stage_name: a registered stage ("ingest", "score", ...) or a ``module:Class`` spec.
        run_dir: the run folder, ``runs/<name>``, or an object-store URI (``s3://bucket/runs/<name>``, a str).
        options: stage options overriding ``stages/<stage>.yaml`` (after ``config_file_options``).
        force: redo every task even if its inputs and config are unchanged.
        workers: parallel worker processes (local) or the Ray CPU limit per task (ray).
        executor: "local" or "ray".
        actors: with ``executor="ray"``, the actor pool that runs model stages (:class:`ActorOptions`).
    """
    stage_cls = load_stage(stage_name)
    stage = stage_cls()
    config = build_config(stage_cls.config_cls, stage_cls.name, config_file_options, options)
    cfg_hash = config_hash(config)
    command = f"fte {stage_cls.name} --run {run_dir}"
    if is_uri(run_dir):
        store = ObjectStore(str(run_dir))
        ctx = RunContext(scratch_run_dir(store.uri), stage_cls.name, seed=seed, device=device,
                         show_progress=show_progress, store=store.uri)
        ctx.stage_dir.mkdir(parents=True, exist_ok=True)
        with store_lock(store, stage_cls.name, command):
            remote.pull_manifests(store, ctx.run_dir, [*_manifest_stages(stage), stage_cls.name])
            for name in stage.inputs + stage.optional_inputs:
                remote.pull_outputs(store, ctx.run_dir, name)
            return _run_locked(stage, stage_name, config, cfg_hash, ctx, force, workers, executor, seed, store, actors)
    ctx = RunContext(Path(run_dir), stage_cls.name, seed=seed, device=device, show_progress=show_progress)
    ctx.stage_dir.mkdir(parents=True, exist_ok=True)
    with stage_lock(ctx.stage_dir, command):
        return _run_locked(stage, stage_name, config, cfg_hash, ctx, force, workers, executor, seed, None, actors)


def _upstream_expected(stage: Stage, ctx: RunContext, store: ObjectStore | None) -> dict[Path, str]:
    """sha256 of every upstream output as its manifest records it; refuses upstream stages being written now."""
    expected: dict[Path, str] = {}
    for name in stage.inputs + stage.optional_inputs:
        upstream = ctx.stage_output_dir(name)
        holder = read_store_lock(store, name) if store is not None else read_lock(upstream)
        if holder is not None and holder_alive(holder):
            raise StageLockedError(f"stage {name!r} (input of {stage.name!r}) is being written right now: pid "
                                   f"{holder.get('pid', '?')} on host {holder.get('host', '?')}; wait for it to finish")
        manifest = load_manifest(upstream)
        if manifest is not None:
            expected.update(recorded_hashes(upstream, manifest))
    return expected


def _verify_inputs(task: ShardTask, hashes: dict[str, list[str]], expected: dict[Path, str]) -> None:
    """Raises UpstreamMismatchError when an input file's content hash is not the one its manifest records."""
    for name, paths in sorted(task.inputs.items()):
        for path, actual in zip(paths, hashes[name]):
            want = expected.get(Path(path))
            if want is not None and want != actual:
                raise UpstreamMismatchError(
                    f"{path}: content differs from what the {name!r} manifest records (sha256 {actual[:12]} != "
                    f"{want[:12]}: changed since, or written by two runs at once); re-run `fte {name} --force`"
                )


def _write_manifest(ctx: RunContext, manifest: dict[str, Any], store: ObjectStore | None) -> None:
    """The manifest, atomically: rename locally; for a store run also uploaded (temporary key, then its key)."""
    atomic_write_json(manifest_path(ctx.stage_dir), manifest)
    if store is not None:
        store.put(manifest_path(ctx.stage_dir), f"{ctx.stage}/{MANIFEST_NAME}")


def _run_locked(
    stage: Stage, stage_name: str, config: Any, cfg_hash: str, ctx: RunContext, force: bool, workers: int, executor: str,
    seed: int, store: ObjectStore | None, actors: ActorOptions,
) -> dict[str, Any]:
    """:func:`run_stage` while holding the stage's lock."""
    started = time.perf_counter()
    stage_cls = type(stage)
    tasks = stage.plan(config, ctx)
    expected = _upstream_expected(stage, ctx, store)
    previous = None if force else load_manifest(ctx.stage_dir)
    old_shards = (previous or {}).get("shards", {})
    hash_cache: dict[Path | str, str] = {}
    stores: dict[str, ObjectStore] = {}
    manifest: dict[str, Any] = {
        "stage": stage_cls.name,
        "kind": stage.kind,
        "package_version": __version__,
        "config": config_to_dict(config),
        "config_hash": cfg_hash,
        "seed": seed,
        "executor": executor,
        "actors": asdict(actors) if executor == "ray" and stage.holds_model else None,
        "workers": workers,
        "status": "running",
        "started_at": _now(),
        "num_tasks": len(tasks),
        "shards": {},
    }
    pending: list[ShardTask] = []
    keys: dict[int, str] = {}
    task_hashes: dict[int, dict[str, list[str]]] = {}
    for task in tasks:
        hashes = task_hashes[task.index] = _input_hashes(task, hash_cache, stores)
        _verify_inputs(task, hashes, expected)
        key = keys[task.index] = task_key(cfg_hash, hashes, __version__)
        name = _entry_name(stage, task)
        if _is_done(old_shards.get(name), key, ctx.stage_dir, name, store):
            manifest["shards"][name] = {**old_shards[name], "skipped": True}
        else:
            manifest["shards"][name] = {"index": task.index, "status": "pending", "key": key, "input_hashes": hashes}
            pending.append(task)
    _remove_stale_outputs(ctx.stage_dir, {_entry_name(stage, t) for t in tasks}, stage)
    if store is not None:
        prefix = (stage.output_prefix or stage.name) + "-" if stage.kind == "map" else None
        remote.remove_stale(store, ctx.stage, {_entry_name(stage, t) for t in tasks}, prefix)
    _write_manifest(ctx, manifest, store)
    log.info("%s: %d tasks, %d to run, %d already done", stage_name, len(tasks), len(pending), len(tasks) - len(pending))

    bar = ctx.progress(range(len(pending)), desc=f"{stage_name}", total=len(pending), unit="shard")
    bar_iter = iter(bar)
    for task, entry in _run_tasks(stage, stage_name, pending, config, ctx, executor, workers, task_hashes, actors):
        name = _entry_name(stage, task)
        entry["key"] = keys[task.index]
        entry["input_hashes"] = manifest["shards"][name]["input_hashes"]
        manifest["shards"][name] = entry
        _write_manifest(ctx, manifest, store)
        if entry["status"] != "done":
            log.error("%s: %s failed: %s", stage_name, name, entry.get("error"))
        next(bar_iter, None)
    bar.close()

    shards = manifest["shards"].values()
    failed = [name for name, e in manifest["shards"].items() if e["status"] != "done"]
    manifest["failures"] = [f for e in shards for f in e.get("failures", [])]
    manifest["num_failures"] = len(manifest["failures"])
    manifest["num_rows"] = int(sum(e.get("rows", 0) for e in shards))
    manifest["status"] = "failed" if failed else "complete"
    if not failed:
        if store is not None:  # finalize reads the stage's outputs, which other nodes may have written
            atomic_write_json(manifest_path(ctx.stage_dir), manifest)
            remote.pull_outputs(store, ctx.run_dir, ctx.stage)
        manifest.update(stage.finalize(config, ctx, manifest))
    manifest["finished_at"] = _now()
    manifest["seconds"] = round(time.perf_counter() - started, 3)
    _write_manifest(ctx, manifest, store)
    for failure in manifest["failures"]:
        log.warning("%s: skipped %s", stage_name, _describe(failure))
    return manifest


def _describe(failure: dict[str, Any]) -> str:
    parts = [failure.get("source", "?")]
    if failure.get("scene"):
        parts.append(f"scene={failure['scene']}")
    if failure.get("field"):
        parts.append(f"field={failure['field']}")
    return " ".join(parts) + f": {failure.get('error')}"


def _remove_stale_outputs(stage_dir: Path, expected: set[str], stage: Stage) -> None:
    """Deletes leftover temporary files and shards of an earlier plan (e.g. a different shard count)."""
    for p in stage_dir.glob(".*.tmp"):
        p.unlink(missing_ok=True)
    if stage.kind != "map":
        return
    prefix = (stage.output_prefix or stage.name) + "-"
    for p in stage_dir.glob(f"{prefix}*.parquet"):
        if p.name not in expected:
            p.unlink()
