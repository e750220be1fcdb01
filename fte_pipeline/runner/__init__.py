"""Staged, resumable batch execution: stages, manifests, atomic writes, local and Ray executors."""

from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage

__all__ = ["Failure", "RunContext", "ShardResult", "ShardTask", "Stage"]
