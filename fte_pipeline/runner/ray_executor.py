"""Distributed execution on Ray: one Ray task per shard, same atomic writes and manifest as local runs.

Each task runs :func:`fte_pipeline.runner.executor.execute_task` on a Ray worker, which writes
its output shard atomically to the shared run folder (a network file system on a cluster) and
returns the manifest entry; the driver records entries as they finish, so a killed driver
resumes exactly like a local run. ``ray.init`` connects to ``$RAY_ADDRESS`` when it is set
(an existing cluster), else starts a local Ray instance.
"""

from __future__ import annotations

import os
import sys
from dataclasses import replace
from typing import Any, Iterator

from fte_pipeline.runner.stage import RunContext, ShardTask


def _ray():
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise RuntimeError("the ray executor needs the ray extra: pip install 'fte_pipeline[ray]'") from exc
    return ray


def run_tasks_on_ray(
    stage_name: str, tasks: list[ShardTask], config: Any, ctx: RunContext, hashes: dict[int, dict[str, list[str]]],
    cpus_per_task: int = 1,
) -> Iterator[tuple[ShardTask, dict[str, Any]]]:
    """Runs ``tasks`` as Ray tasks and yields (task, manifest entry) in completion order."""
    ray = _ray()
    from fte_pipeline.runner.executor import execute_task

    started_here = False
    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS")
        # Workers import stages by module path: give them the driver's import path.
        paths = [p for p in sys.path if p and os.path.isdir(p)]
        runtime_env = {"env_vars": {"PYTHONPATH": os.pathsep.join(paths)}}
        ray.init(address=address, include_dashboard=False, log_to_driver=False, runtime_env=runtime_env)
        started_here = True
    try:
        remote = ray.remote(num_cpus=max(1, cpus_per_task), max_retries=1)(execute_task)
        quiet_ctx = replace(ctx, run_dir=ctx.run_dir.resolve(), show_progress=False)
        refs = {remote.remote(stage_name, t, config, quiet_ctx, hashes[t.index]): t for t in tasks}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield refs[ref], ray.get(ref)
    finally:
        if started_here:
            ray.shutdown()
