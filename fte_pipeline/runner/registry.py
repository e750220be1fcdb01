"""Where each stage and extra CLI command lives (imported lazily, so ``fte --help`` stays fast)."""

from __future__ import annotations

import importlib

#: stage name -> ("module:Class", one-line description), in pipeline order.
STAGES: dict[str, tuple[str, str]] = {
    "ingest": ("fte_pipeline.sources.stage:IngestStage", "real driving logs -> canonical scene shards"),
    "filter": ("fte_pipeline.filter.stage:FilterStage", "flag challenging scenes with the VLM prompt"),
    "train-planner": ("fte_pipeline.planner.train_stage:TrainPlannerStage", "train the diffusion trajectory planner"),
    "expand": ("fte_pipeline.planner.expand_stage:ExpandStage", "sample intra-/inter-intent candidates (scaled DDIM noise)"),
    "score": ("fte_pipeline.scoring.stage:ScoreStage", "PDMS v1.1 / EPDMS v2 / SDR for every candidate and the human GT"),
    "select": ("fte_pipeline.selection.stage:SelectStage", "safety threshold + greedy geometric diversity"),
    "cot": ("fte_pipeline.cot.stage:CotStage", "four-stage chain of thought per selected sample"),
    "stats": ("fte_pipeline.export.stats_stage:StatsStage", "step-wise normalization statistics"),
    "export": ("fte_pipeline.export.stage:ExportStage", "SFT (LLaMA-Factory) and RL (EasyR1/verl) Parquet shards"),
}

#: extra command name -> ("module:function(argv) -> int", description).
COMMANDS: dict[str, tuple[str, str]] = {
    "serve-scorer": ("fte_pipeline.scoring.server:main", "HTTP PDM scoring service (Curious-VLA server API)"),
    "report": ("fte_pipeline.runner.report:main", "summary table and plots of a run"),
}


def _load(spec: str):
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)


def load_stage(name: str):
    """The stage class of a registered stage name, or of a ``module:Class`` spec (plugins, tests)."""
    if name in STAGES:
        return _load(STAGES[name][0])
    if ":" in name:
        return _load(name)
    raise KeyError(f"unknown stage {name!r}; stages: {', '.join(STAGES)}")


def load_command(name: str):
    return _load(COMMANDS[name][0])
