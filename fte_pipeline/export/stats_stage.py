"""The ``stats`` stage (reduce): the normalization statistics every exported trajectory string uses.

Reads the ``cot`` shards (the samples that will be exported; ``kind="human"`` rows are the logged GT, the other
kinds FTE expansions) and writes ``runs/<run>/stats/stats.json`` in the released schema
``{"mean": [[x, y, h] x 8], "std": [[x, y, h] x 8], "num_points": int}``, either computed over the GT only or over
GT + expansions, or the released navtrain statistics (for compatibility with released checkpoints).

Beside it, ``stats_provenance.json`` records where the statistics come from (source, trajectory set, point
count, options) and their :meth:`TrajectoryStats.fingerprint`, which the export stamps on every RL row and
the shipped reward functions check. With no usable trajectory at all (a run whose every log failed) the
released statistics are written and a ``Failure`` says so. Computing statistics from fewer than ``min_points`` trajectories is
refused unless ``allow_few_points`` is set: such statistics differ from the released navtrain ones (mean x
at 4 s 28.4 m on the bundled sample against 17.8 m), and a trainer that decodes with the wrong file gets
trajectories metres off without any error.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import pyarrow.parquet as pq

from fte_pipeline.export.stats import compute_stats
from fte_pipeline.scene.trajectory_text import TrajectoryStats, navtrain_stats
from fte_pipeline.runner.atomic import atomic_write_json, atomic_write_text
from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage
from fte_pipeline.scene.codec import arrow_to_poses

STATS_FILE = "stats.json"
PROVENANCE_FILE = "stats_provenance.json"
#: The documented minimum of trajectories for ``source: computed`` (override with ``allow_few_points``).
MIN_POINTS = 1000
SOURCES = ("computed", "navtrain")
TRAJECTORY_SETS = ("gt", "gt+expansions")


@dataclass
class StatsConfig:
    source: str = field(default="computed", metadata={"help": "computed (from this run's cot samples) or navtrain (the released stats)"})
    trajectories: str = field(default="gt", metadata={"help": "computed over: gt (human rows only) or gt+expansions"})
    ddof: int = field(default=0, metadata={"help": "delta degrees of freedom of the std (0: population std)"})
    min_std: float = field(default=1e-3, metadata={"help": "floor on every std entry (metres / radians)"})
    min_points: int = field(
        default=MIN_POINTS,
        metadata={"help": "source computed: refuse to compute statistics from fewer trajectories than this"},
    )
    allow_few_points: bool = field(
        default=False, metadata={"help": "compute statistics from fewer than min_points trajectories anyway"}
    )

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"stats.source must be one of {SOURCES}, got {self.source!r}")
        if self.trajectories not in TRAJECTORY_SETS:
            raise ValueError(f"stats.trajectories must be one of {TRAJECTORY_SETS}, got {self.trajectories!r}")


def check_point_count(n: int, config: StatsConfig) -> None:
    """Raises ValueError if ``n`` trajectories are too few to compute statistics from under ``config``."""
    if n <= config.ddof:
        raise ValueError(f"stats: {n} usable {config.trajectories} trajectories in the cot shards, too few")
    if n < config.min_points and not config.allow_few_points:
        raise ValueError(
            f"stats: only {n} {config.trajectories} trajectories in the cot shards, fewer than min_points="
            f"{config.min_points}; statistics this small differ from the released navtrain ones, and a trainer "
            "decoding with the other file gets trajectories metres off. Use --source navtrain (the released "
            "statistics: the choice for fine-tuning released checkpoints) or pass --allow-few-points"
        )


def stats_provenance(stats: TrajectoryStats, config: StatsConfig) -> dict:
    """What ``stats_provenance.json`` records: fingerprint, origin, point count and the options used."""
    if config.source == "navtrain":
        origin = "released Curious-VLA stats/trajectory_stats_train.json (navtrain human GT futures)"
    else:
        origin = f"computed by the stats stage over this run's cot {config.trajectories} trajectories"
    return {
        "fingerprint": stats.fingerprint(),
        "source": config.source,
        "origin": origin,
        "trajectories": config.trajectories if config.source == "computed" else "gt",
        "num_points": stats.num_points,
        "min_points": config.min_points,
        "below_min_points": config.source == "computed" and stats.num_points < config.min_points,
        "ddof": config.ddof,
        "min_std": config.min_std,
    }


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
            if len(poses) > config.ddof:
                check_point_count(len(poses), config)
                stats = compute_stats(poses, ddof=config.ddof, min_std=config.min_std)
            else:  # nothing to compute from (e.g. every log of the run failed): carry on with the released stats
                stats, config = navtrain_stats(), dataclasses.replace(config, source="navtrain")
                failures.append(Failure(
                    "cot", f"{len(poses)} usable {config.trajectories} trajectories, none to compute statistics from: "
                    "stats.json holds the released navtrain statistics", field="poses",
                ))
        provenance = stats_provenance(stats, config)
        atomic_write_text(ctx.stage_dir / STATS_FILE, stats.to_json())
        atomic_write_json(ctx.stage_dir / PROVENANCE_FILE, provenance)
        summary = {"rows": stats.num_points, "source": config.source, "trajectories": config.trajectories,
                   "fingerprint": provenance["fingerprint"]}
        return ShardResult(failures=failures, artifacts=[STATS_FILE, PROVENANCE_FILE], stats=summary)
