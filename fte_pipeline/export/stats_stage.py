"""The ``stats`` stage (reduce): the normalization statistics every exported trajectory string uses.

Reads the ``cot`` shards (the samples that will be exported; ``kind="human"`` rows are the logged GT, the other
kinds FTE expansions) and writes ``runs/<run>/stats/stats.json`` in the released schema
``{"mean": [[x, y, h] x 8], "std": [[x, y, h] x 8], "num_points": int}``, either computed over the GT only or over
GT + expansions, or the released navtrain statistics (for compatibility with released checkpoints).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow.parquet as pq

from fte_pipeline.export.stats import compute_stats
from fte_pipeline.export.trajectory_text import navtrain_stats
from fte_pipeline.runner.atomic import atomic_write_text
from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage
from fte_pipeline.scene.codec import arrow_to_poses

STATS_FILE = "stats.json"
SOURCES = ("computed", "navtrain")
TRAJECTORY_SETS = ("gt", "gt+expansions")


@dataclass
class StatsConfig:
    source: str = field(default="computed", metadata={"help": "computed (from this run's cot samples) or navtrain (the released stats)"})
    trajectories: str = field(default="gt", metadata={"help": "computed over: gt (human rows only) or gt+expansions"})
    ddof: int = field(default=0, metadata={"help": "delta degrees of freedom of the std (0: population std)"})
    min_std: float = field(default=1e-3, metadata={"help": "floor on every std entry (metres / radians)"})

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"stats.source must be one of {SOURCES}, got {self.source!r}")
        if self.trajectories not in TRAJECTORY_SETS:
            raise ValueError(f"stats.trajectories must be one of {TRAJECTORY_SETS}, got {self.trajectories!r}")


def training_trajectories(paths, gt_only: bool) -> tuple[np.ndarray, list[Failure]]:
    """(N, 8, 3) finite poses of the cot rows (only ``kind="human"`` if ``gt_only``) and the skipped rows."""
    chunks, failures = [], []
    for path in paths:
        table = pq.read_table(path, columns=["token", "candidate_id", "kind", "poses"])
        poses = arrow_to_poses(table.column("poses"))
        keep = np.ones(len(poses), dtype=bool)
        if gt_only:
            keep &= np.array(table.column("kind").to_pylist(), dtype=object) == "human"
        finite = np.isfinite(poses).all(axis=(1, 2))
        tokens, ids = table.column("token").to_pylist(), table.column("candidate_id").to_pylist()
        for i in np.flatnonzero(keep & ~finite):
            failures.append(Failure(str(path), f"sample {ids[i]!r} has non-finite poses", scene=tokens[i], field="poses"))
        chunks.append(poses[keep & finite])
    return (np.concatenate(chunks) if chunks else np.zeros((0, 8, 3))), failures


class StatsStage(Stage):
    name = "stats"
    config_cls = StatsConfig
    inputs = ("cot",)
    kind = "reduce"
    description = "step-wise normalization statistics"

    def run_shard(self, task: ShardTask, config: StatsConfig, ctx: RunContext) -> ShardResult:
        failures: list[Failure] = []
        if config.source == "navtrain":
            stats = navtrain_stats()
        else:
            poses, failures = training_trajectories(task.input_paths("cot"), gt_only=config.trajectories == "gt")
            if len(poses) <= config.ddof:
                raise ValueError(f"stats: {len(poses)} usable {config.trajectories} trajectories in the cot shards, too few")
            stats = compute_stats(poses, ddof=config.ddof, min_std=config.min_std)
        atomic_write_text(ctx.stage_dir / STATS_FILE, stats.to_json())
        summary = {"rows": stats.num_points, "source": config.source, "trajectories": config.trajectories}
        return ShardResult(failures=failures, artifacts=[STATS_FILE], stats=summary)
