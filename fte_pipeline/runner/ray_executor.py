"""Distributed execution on Ray: map stages as Ray tasks, model stages as a pool of actors.

Each shard runs :func:`fte_pipeline.runner.executor.execute_task` in a Ray worker process, which
writes its output atomically (into the run folder, or for a run on an object store into its node's
scratch copy and then the store) and returns the manifest entry; the driver records entries as they
finish, so a killed driver resumes exactly like a local run.

Stages that hold a model (``Stage.holds_model``: the expand planner, the VLM filter and CoT teacher,
the scorer with its per-scene caches) run on ``actors`` long-lived :class:`StageWorker` actors with
``cpus_per_actor`` / ``gpus_per_actor`` each: shards stream to whichever actor is free, and an actor's
process keeps the stage's model caches, so a model loads once per actor, not once per shard. With
``actors=0`` every stage runs as plain tasks. ``ray.init`` connects to ``$RAY_ADDRESS`` when it is
set (an existing cluster), else starts a local Ray instance.
"""

from __future__ import annotations

import logging
import os
import sys
from dataclasses import replace
from typing import Any, Iterator

from fte_pipeline.runner.stage import RunContext, ShardTask

log = logging.getLogger("fte.runner")


def _ray():
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise RuntimeError("the ray executor needs the ray extra: pip install 'fte_pipeline[ray]'") from exc
    return ray


class StageWorker:
    """A Ray actor running the shards of one stage; its process keeps the stage's models between shards."""

    def __init__(self, stage_name: str, log_level: int):
        fte = logging.getLogger("fte")  # the driver's log level; lines go to the actor's stderr (Ray's worker log)
        fte.setLevel(log_level)
        if not fte.handlers:
            handler = logging.StreamHandler()
            handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
            fte.addHandler(handler)
            fte.propagate = False
        self.stage_name = stage_name

    def run(self, task: ShardTask, config: Any, ctx: RunContext, hashes: dict[str, list[str]]) -> tuple[int, dict[str, Any]]:
        from fte_pipeline.runner.executor import execute_task

        return task.index, execute_task(self.stage_name, task, config, ctx, hashes)


def run_tasks_on_ray(
    stage_name: str, tasks: list[ShardTask], config: Any, ctx: RunContext, hashes: dict[int, dict[str, list[str]]],
    *, actors: int = 0, cpus_per_actor: float = 1.0, gpus_per_actor: float = 0.0, cpus_per_task: float = 1.0,
) -> Iterator[tuple[ShardTask, dict[str, Any]]]:
    """Runs ``tasks`` on Ray (an actor pool when ``actors`` > 0) and yields (task, manifest entry) as they finish."""
    ray = _ray()
    from fte_pipeline.runner.executor import execute_task

    started_here = False
    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS")
        # Workers import stages by module path: give them the driver's import path.
        paths = [p for p in sys.path if p and os.path.isdir(p)]
        runtime_env = {"env_vars": {"PYTHONPATH": os.pathsep.join(paths)}}
        ray.init(address=address, include_dashboard=False, log_to_driver=actors > 0, runtime_env=runtime_env)
        started_here = True
    quiet_ctx = replace(ctx, run_dir=ctx.run_dir.resolve(), show_progress=False)
    try:
        if actors > 0 and tasks:
            from ray.util import ActorPool

            size = min(actors, len(tasks))
            actor_cls = ray.remote(num_cpus=cpus_per_actor, num_gpus=gpus_per_actor, max_restarts=1)(StageWorker)
            level = logging.getLogger("fte").getEffectiveLevel()
            workers = [actor_cls.remote(stage_name, level) for _ in range(size)]
            log.info("%s: %d shards on %d actors (%g CPUs, %g GPUs each)", stage_name, len(tasks), size, cpus_per_actor, gpus_per_actor)
            by_index = {t.index: t for t in tasks}
            try:
                results = ActorPool(workers).map_unordered(lambda a, t: a.run.remote(t, config, quiet_ctx, hashes[t.index]), tasks)
                for index, entry in results:
                    yield by_index[index], entry
            finally:  # free the actors' CPUs / GPUs for the next stage
                for worker in workers:
                    ray.kill(worker)
            return
        remote = ray.remote(num_cpus=cpus_per_task, max_retries=1)(execute_task)
        refs = {remote.remote(stage_name, t, config, quiet_ctx, hashes[t.index]): t for t in tasks}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield refs[ref], ray.get(ref)
    finally:
        if started_here:
            ray.shutdown()
