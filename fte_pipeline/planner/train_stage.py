"""``fte train-planner``: train the diffusion planner on the ingested scenes (a reduce stage).

Reads every ``ingest`` shard (or, with ``train_stride_s`` > 0, windows re-cut at that finer stride by
re-running the ingest stage with the run's own ingest configuration into ``<run>/train-planner/windows/``),
splits the scenes into train / validation **by log id** (seeded by the run seed), encodes them (:mod:`fte_pipeline.planner.features`, plus mirrored copies when ``mirror``),
trains (:mod:`fte_pipeline.planner.train`) on ``--device`` (cpu by default) and writes the artifacts
``planner.pt`` (config + normalization + weights), ``loss_curve.png`` and ``training.json`` (history,
split, counts). Scenes that cannot be encoded are recorded as failures.

Scaling up (navtrain on a GPU): ``fte train-planner --device cuda --epochs 200 --max-minutes 600
--batch-size 512 --d-model 256 --num-layers 6`` (see docs/planner.md).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from fte_pipeline.planner.checkpoint import checkpoint_bytes
from fte_pipeline.planner.features import FeatureConfig, FeatureError, scene_features, stack_features
from fte_pipeline.planner.model import ModelConfig, TrajectoryDenoiser
from fte_pipeline.planner.normalization import TrajectoryNormalizer
from fte_pipeline.planner.train import TrainSettings, loss_curve_png, train_denoiser
from fte_pipeline.runner.atomic import atomic_write_bytes, atomic_write_text
from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage
from fte_pipeline.scene.datatypes import Scene
from fte_pipeline.scene.io import read_scenes

CHECKPOINT_NAME = "planner.pt"


@dataclass
class TrainPlannerConfig:
    epochs: int = field(default=60, metadata={"help": "training epochs over the (augmented) training scenes"})
    max_minutes: float = field(
        default=0.0,
        metadata={"help": "optional wall-clock bound in minutes, 0 = none: stop at the first epoch end past it (the result then depends on machine speed)"},
    )
    batch_size: int = field(default=64, metadata={"help": "training batch size (scenes)"})
    lr: float = field(default=1e-3, metadata={"help": "AdamW peak learning rate (linear warmup, cosine decay)"})
    weight_decay: float = field(default=0.05, metadata={"help": "AdamW weight decay"})
    warmup_steps: int = field(default=100, metadata={"help": "linear learning-rate warmup steps"})
    val_fraction: float = field(default=0.2, metadata={"help": "share of logs held out for validation (at least one log when there are two or more)"})
    mirror: bool = field(default=True, metadata={"help": "add each training scene mirrored about the ego x axis (left <-> right command)"})
    agent_dropout: float = field(default=0.3, metadata={"help": "probability of hiding each agent token in a training example"})
    command_dropout: float = field(default=0.1, metadata={"help": "probability of replacing a training example's command by 'unknown'"})
    keep_best: bool = field(default=True, metadata={"help": "keep the weights of the epoch with the lowest validation loss (early stopping)"})
    noisings: int = field(default=4, metadata={"help": "(timestep, noise) draws per scene per step; one scene encoding serves them all"})
    normalization: str = field(default="navsim", metadata={"help": "trajectory box: 'navsim' (ReCogDrive's fixed NAVSIM box) or 'fit' (training data + 10 percent margin)"})
    d_model: int = field(default=128, metadata={"help": "token width"})
    num_heads: int = field(default=4, metadata={"help": "attention heads"})
    num_layers: int = field(default=3, metadata={"help": "denoiser blocks (self-attention + cross-attention + MLP)"})
    scene_layers: int = field(default=1, metadata={"help": "transformer layers over the scene tokens"})
    ffn_mult: int = field(default=2, metadata={"help": "MLP hidden width / d_model"})
    num_agents: int = field(default=16, metadata={"help": "nearest agents encoded as tokens"})
    num_lanes: int = field(default=32, metadata={"help": "nearest lane-centerline pieces encoded as tokens"})
    lane_points: int = field(default=10, metadata={"help": "points per lane piece"})
    lane_piece_length: float = field(default=20.0, metadata={"help": "arc length of a lane piece, metres"})
    radius: float = field(default=60.0, metadata={"help": "agents and lanes farther than this from the ego are ignored, metres"})
    train_stride_s: float = field(
        default=0.1,
        metadata={"help": "re-cut training windows from the ingest stage's sources at this stride, seconds (0: train on the run's ingest scenes as they are)"},
    )
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0: torch's default; 1 is faster on a machine busy with other work)"})

    def feature_config(self) -> FeatureConfig:
        return FeatureConfig(self.num_agents, self.num_lanes, self.lane_points, self.lane_piece_length, self.radius)

    def model_config(self) -> ModelConfig:
        return ModelConfig(self.d_model, self.num_heads, self.num_layers, self.scene_layers, self.ffn_mult)

    def settings(self, seed: int) -> TrainSettings:
        return TrainSettings(self.epochs, self.max_minutes, self.batch_size, self.lr, self.weight_decay, self.warmup_steps, self.agent_dropout, self.command_dropout, self.noisings, self.keep_best, seed)


def split_logs(log_ids: list[str], val_fraction: float, seed: int) -> tuple[set[str], set[str]]:
    """Seeded split of the distinct ``log_ids`` into (train logs, validation logs)."""
    logs = sorted(set(log_ids))
    order = np.random.default_rng(seed).permutation(len(logs))
    n_val = 0 if len(logs) < 2 or val_fraction <= 0 else min(len(logs) - 1, max(1, round(val_fraction * len(logs))))
    val = {logs[i] for i in order[:n_val]}
    return set(logs) - val, val


def encode_scenes(
    scenes: list[Scene], cfg: FeatureConfig, mirror: bool, source: str
) -> tuple[list[dict[str, np.ndarray]], list[Failure]]:
    """Feature dicts of ``scenes`` (and their mirror images); unencodable scenes become failures."""
    items, failures = [], []
    for scene in scenes:
        try:
            if not np.all(np.isfinite(scene.ego.future_poses)):
                raise FeatureError(scene.token, "ego.future_poses", "contains non-finite values (no training target)")
            items.append(scene_features(scene, cfg))
            if mirror:
                items.append(scene_features(scene, cfg, mirror=True))
        except FeatureError as exc:
            failures.append(Failure(source=source, error=str(exc), scene=scene.token, field=exc.field))
    return items, failures


class TrainPlannerStage(Stage):
    name = "train-planner"
    config_cls = TrainPlannerConfig
    inputs = ("ingest",)
    kind = "reduce"
    description = "train the diffusion trajectory planner (eps-MSE, cosine T=100) on the ingested scenes"

    def training_shards(self, task: ShardTask, config: TrainPlannerConfig, ctx: RunContext) -> list[Path]:
        """The run's scene shards, or (``train_stride_s`` > 0) windows re-cut at that stride from the same sources."""
        if config.train_stride_s <= 0:
            return task.input_paths("ingest")
        from fte_pipeline.runner.executor import run_stage
        from fte_pipeline.runner.manifest import completed_outputs, load_manifest

        ingest = load_manifest(ctx.stage_output_dir("ingest"))
        if ingest is None or "config" not in ingest:
            raise ValueError(f"train-planner: {ctx.stage_output_dir('ingest')} has no manifest config to re-cut windows from")
        options = {**ingest["config"], "stride_s": config.train_stride_s}
        windows_run = ctx.stage_dir / "windows"
        manifest = run_stage("ingest", windows_run, options, seed=ctx.seed, show_progress=ctx.show_progress)
        if manifest["status"] != "complete":
            raise RuntimeError(f"train-planner: re-cutting windows at {config.train_stride_s} s failed, see {windows_run / 'ingest'}")
        return completed_outputs(windows_run / "ingest") or []

    def run_shard(self, task: ShardTask, config: TrainPlannerConfig, ctx: RunContext) -> ShardResult:
        if config.threads > 0:
            torch.set_num_threads(config.threads)
        fcfg = config.feature_config()
        items: list[dict[str, np.ndarray]] = []
        mirrored: list[dict[str, np.ndarray] | None] = []
        item_logs: list[str] = []
        failures: list[Failure] = []
        shards = self.training_shards(task, config, ctx)
        for path in ctx.progress(shards, desc="train-planner: encoding scenes", unit="shard"):
            for scene in read_scenes(path):
                got, bad = encode_scenes([scene], fcfg, config.mirror, str(path))
                failures += bad
                if got:
                    items.append(got[0])
                    mirrored.append(got[1] if config.mirror else None)
                    item_logs.append(scene.log_id)
        train_logs, val_logs = split_logs(item_logs, config.val_fraction, ctx.seed)
        train_items = [it for it, log in zip(items, item_logs) if log in train_logs]
        train_items += [m for m, log in zip(mirrored, item_logs) if log in train_logs and m is not None]
        val_items = [it for it, log in zip(items, item_logs) if log in val_logs]
        parts = {"train": stack_features(train_items) if train_items else None, "val": stack_features(val_items) if val_items else None}
        if parts["train"] is None:
            raise ValueError(f"train-planner: no encodable training scenes in {len(shards)} scene shards")
        normalizer = TrajectoryNormalizer.named(config.normalization, parts["train"]["target"])
        torch.manual_seed(ctx.seed)
        model = TrajectoryDenoiser(config.model_config(), fcfg)
        log = ctx.logger()
        log.info("training on %d examples (%d logs), validating on %d scenes (%d logs), device %s",
                 len(parts["train"]["target"]), len(train_logs), 0 if parts["val"] is None else len(parts["val"]["target"]), len(val_logs), ctx.device)
        history = train_denoiser(
            model, normalizer, parts["train"], parts["val"], config.settings(ctx.seed), ctx.device,
            progress=lambda it, total: ctx.progress(it, desc="train-planner", total=total, unit="epoch"),
        )
        if history["stopped_by"] == "max_minutes":
            log.warning("stopped after %d of %d epochs by max_minutes=%g", history["epochs_run"], config.epochs, config.max_minutes)
        summary = {
            "train_logs": sorted(train_logs),
            "val_logs": sorted(val_logs),
            "num_train_examples": int(len(parts["train"]["target"])),
            "num_val_scenes": 0 if parts["val"] is None else int(len(parts["val"]["target"])),
            "config": asdict(config),
            "seed": ctx.seed,
            "device": ctx.device,
            **history,
        }
        meta = {k: summary[k] for k in ("train_logs", "val_logs", "num_train_examples", "num_val_scenes", "seed", "epochs_run", "stopped_by", "best_epoch")}
        meta["final_train_loss"] = history["train_loss"][-1]
        meta["final_val_loss"] = history["val_loss"][-1] if history["val_loss"] else float("nan")
        out = Path(ctx.stage_dir)
        atomic_write_bytes(out / CHECKPOINT_NAME, checkpoint_bytes(model, normalizer, meta))
        atomic_write_bytes(out / "loss_curve.png", loss_curve_png(history))
        atomic_write_text(out / "training.json", json.dumps(summary, indent=2, sort_keys=True) + "\n")
        stats = {"rows": summary["num_train_examples"], "final_train_loss": meta["final_train_loss"], "final_val_loss": meta["final_val_loss"],
                 "epochs_run": history["epochs_run"], "stopped_by": history["stopped_by"], "train_seconds": history["seconds"]}
        return ShardResult(failures=failures, artifacts=[CHECKPOINT_NAME, "loss_curve.png", "training.json"], stats=stats)
