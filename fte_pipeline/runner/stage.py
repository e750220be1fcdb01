"""The stage abstraction every pipeline step implements.

A stage maps input shards to output shards under ``runs/<run>/<stage>/``. The runner
(:mod:`fte_pipeline.runner.executor`) plans tasks, skips those already done with identical
inputs and config, runs the rest (locally, in processes, or on Ray), writes each output
atomically and records everything in the stage manifest.

Two shapes of stage exist:

* **map** stages (the default): task ``i`` reads shard ``i`` of every upstream stage (shards
  are aligned: shard ``i`` of every stage covers the scenes of scene shard ``i``) and returns
  an Arrow table that the runner writes as ``<output_prefix>-0000i-of-0000N.parquet``.
* **reduce** stages (``kind = "reduce"``): one task sees every upstream shard and writes its
  own artifacts (a checkpoint, ``stats.json``, an exported dataset) through
  :func:`fte_pipeline.runner.atomic.atomic_write_bytes` and friends, listing them in
  ``ShardResult.artifacts``.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Iterable

import pyarrow as pa


@dataclass
class Failure:
    """One bad input item that was skipped: which file, which scene, which field, and why."""

    source: str
    error: str
    scene: str | None = None
    field: str | None = None

    def __str__(self) -> str:
        where = self.source + (f" scene={self.scene}" if self.scene else "") + (f" field={self.field}" if self.field else "")
        return f"{where}: {self.error}"


@dataclass
class ShardTask:
    """One unit of work.

    Attributes:
        index: task index, 0-based; also the output shard index for map stages.
        num_tasks: total number of tasks of this stage.
        inputs: upstream stage name (or a source name for ingest) -> input files of this task.
        output: output file name (relative to the stage directory) for map stages, else "".
    """

    index: int
    num_tasks: int
    inputs: dict[str, list[Path]]
    output: str = ""

    def input_path(self, name: str) -> Path:
        """The single input file from ``name`` (map stages)."""
        paths = self.inputs[name]
        if len(paths) != 1:
            raise ValueError(f"task {self.index}: expected one input from {name!r}, got {len(paths)}")
        return paths[0]

    def input_paths(self, name: str) -> list[Path]:
        return list(self.inputs.get(name, []))


@dataclass
class ShardResult:
    """What a task produced: an output table (map stages) and/or artifact files, plus failures."""

    table: pa.Table | None = None
    failures: list[Failure] = field(default_factory=list)
    artifacts: list[str] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)


@dataclass
class RunContext:
    """Where a run lives and how it runs.

    Attributes:
        run_dir: ``runs/<run>`` (for a run on an object store: this process's node-local scratch copy of it).
        stage: the stage being run.
        seed: the run seed (stages derive their per-item seeds from it and the item ids).
        device: "cpu" or "cuda".
        show_progress: whether tqdm bars are shown.
        store: URI of the run on an object store (``s3://bucket/runs/demo``), "" for a local run.
    """

    run_dir: Path
    stage: str
    seed: int = 0
    device: str = "cpu"
    show_progress: bool = True
    store: str = ""

    @property
    def stage_dir(self) -> Path:
        return self.run_dir / self.stage

    def stage_output_dir(self, stage: str) -> Path:
        return self.run_dir / stage

    def logger(self) -> logging.Logger:
        return logging.getLogger(f"fte.{self.stage}")

    def progress(self, iterable: Iterable, desc: str = "", total: int | None = None, unit: str = "it"):
        """A tqdm progress bar over ``iterable`` (silent when progress is off)."""
        from tqdm.auto import tqdm

        return tqdm(iterable, desc=desc or self.stage, total=total, unit=unit, disable=not self.show_progress, leave=False)


class Stage:
    """Base class of pipeline stages; subclasses set the class attributes and ``run_shard``.

    Class attributes:
        name: stage name (CLI subcommand, directory name under the run).
        config_cls: dataclass of options; defaults come from ``stages/<name>.yaml`` overlaid by CLI flags.
        inputs: upstream stage names whose shard ``i`` feeds task ``i`` (map) or all shards (reduce).
        optional_inputs: upstream stages used when present (e.g. filter results for expand).
        output_prefix: output shard name prefix for map stages.
        kind: "map" or "reduce".
        holds_model: whether tasks load a model (or per-process caches) worth keeping between shards: on Ray such
            stages run on an actor pool (``fte <stage> --executor ray --actors N``).
        description: one line for ``fte --help``.
    """

    name: ClassVar[str] = ""
    config_cls: ClassVar[type] = object
    inputs: ClassVar[tuple[str, ...]] = ()
    optional_inputs: ClassVar[tuple[str, ...]] = ()
    output_prefix: ClassVar[str] = ""
    kind: ClassVar[str] = "map"
    holds_model: ClassVar[bool] = False
    description: ClassVar[str] = ""

    def plan(self, config: Any, ctx: RunContext) -> list[ShardTask]:
        """Default planning: one task per shard of the first upstream stage (aligned shards)."""
        from fte_pipeline.runner.manifest import completed_outputs

        if not self.inputs:
            raise NotImplementedError(f"stage {self.name!r} has no inputs and must override plan()")
        per_input = {}
        for name in self.inputs + self.optional_inputs:
            outputs = completed_outputs(ctx.stage_output_dir(name))
            if outputs is None:
                if name in self.optional_inputs:
                    continue
                raise FileNotFoundError(
                    f"stage {self.name!r} needs the output of stage {name!r} in {ctx.stage_output_dir(name)}; run `fte {name}` first"
                )
            per_input[name] = outputs
        first = per_input[self.inputs[0]]
        if self.kind == "reduce":
            return [ShardTask(0, 1, {name: list(paths) for name, paths in per_input.items()})]
        for name, paths in per_input.items():
            if len(paths) != len(first):
                raise ValueError(f"stage {name!r} has {len(paths)} shards but {self.inputs[0]!r} has {len(first)}")
        n = len(first)
        prefix = self.output_prefix or self.name
        return [
            ShardTask(i, n, {name: [paths[i]] for name, paths in per_input.items()}, output=f"{prefix}-{i:05d}-of-{n:05d}.parquet")
            for i in range(n)
        ]

    def run_shard(self, task: ShardTask, config: Any, ctx: RunContext) -> ShardResult:
        raise NotImplementedError

    def finalize(self, config: Any, ctx: RunContext, manifest: dict[str, Any]) -> dict[str, Any]:
        """Called once after all tasks succeeded or were skipped; returns extra manifest fields."""
        return {}


def config_to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
