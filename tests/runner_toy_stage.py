"""A small deterministic stage used by the runner tests (importable as ``runner_toy_stage:ToyStage``)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage


@dataclass
class ToyConfig:
    num_shards: int = field(default=4, metadata={"help": "tasks to plan"})
    rows_per_shard: int = field(default=5, metadata={"help": "rows each task writes"})
    raise_on_shard: int = field(default=-1, metadata={"help": "raise inside this task"})
    bad_row: int = field(default=-1, metadata={"help": "record row i of every shard as a skipped bad item"})


class ToyStage(Stage):
    name = "toy"
    config_cls = ToyConfig
    output_prefix = "toy"

    def plan(self, config: ToyConfig, ctx: RunContext) -> list[ShardTask]:
        n = config.num_shards
        return [ShardTask(i, n, {}, output=f"toy-{i:05d}-of-{n:05d}.parquet") for i in range(n)]

    def run_shard(self, task: ShardTask, config: ToyConfig, ctx: RunContext) -> ShardResult:
        if task.index == int(os.environ.get("TOY_DIE_ON_SHARD", "-1")):  # simulates a kill, config unchanged
            os._exit(137)
        if task.index == config.raise_on_shard:
            raise RuntimeError(f"toy failure in task {task.index}")
        rng = np.random.default_rng([ctx.seed, task.index])
        ids, values, failures = [], [], []
        for r in range(config.rows_per_shard):
            if r == config.bad_row:
                failures.append(Failure(source=f"toy-input-{task.index}", scene=f"s{task.index}-{r}", field="value", error="NaN value"))
                continue
            ids.append(f"s{task.index}-{r}")
            values.append(float(rng.normal()))
        return ShardResult(table=pa.table({"id": ids, "value": values}), failures=failures)


@dataclass
class CopyConfig:
    scale: float = field(default=1.0, metadata={"help": "factor applied to every value"})


class CopyStage(Stage):
    """A map stage reading the toy stage's shards (importable as ``runner_toy_stage:CopyStage``)."""

    name = "copy"
    config_cls = CopyConfig
    inputs = ("toy",)
    output_prefix = "copy"

    def run_shard(self, task: ShardTask, config: CopyConfig, ctx: RunContext) -> ShardResult:
        import pyarrow.parquet as pq

        table = pq.read_table(task.input_path("toy"))
        values = np.asarray(table.column("value").to_numpy(), dtype=np.float64) * config.scale
        return ShardResult(table=pa.table({"id": table.column("id"), "value": values}))
