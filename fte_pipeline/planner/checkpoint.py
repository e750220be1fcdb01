"""Planner checkpoints: model config, feature config, normalization and weights in one file.

The file is ``torch.save`` of a dict holding only tensors and primitive types, so it loads with
``torch.load(weights_only=True)`` (no pickled code runs).
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import Any

import torch

from fte_pipeline.planner.features import FeatureConfig
from fte_pipeline.planner.model import ModelConfig, TrajectoryDenoiser
from fte_pipeline.planner.normalization import TrajectoryNormalizer
from fte_pipeline.runner.atomic import atomic_write_bytes

FORMAT = "fte-diffusion-planner/1"


def checkpoint_bytes(model: TrajectoryDenoiser, normalizer: TrajectoryNormalizer, meta: dict[str, Any] | None = None) -> bytes:
    """Serialises a model; ``meta`` must hold primitive values only (training config, losses, split)."""
    payload = {
        "format": FORMAT,
        "model_config": dataclasses.asdict(model.model_cfg),
        "feature_config": dataclasses.asdict(model.feature_cfg),
        "normalization": normalizer.to_dict(),
        "state_dict": {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()},
        "meta": dict(meta or {}),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


def save_checkpoint(path: str | Path, model: TrajectoryDenoiser, normalizer: TrajectoryNormalizer, meta: dict[str, Any] | None = None) -> Path:
    """Writes the checkpoint atomically."""
    return atomic_write_bytes(path, checkpoint_bytes(model, normalizer, meta))


def load_checkpoint(path: str | Path, device: str = "cpu") -> tuple[TrajectoryDenoiser, TrajectoryNormalizer, dict[str, Any]]:
    """Loads (model in eval mode on ``device``, normalizer, meta); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"planner checkpoint {path} does not exist; run `fte train-planner` first or pass --checkpoint")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a loadable planner checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not a planner checkpoint of format {FORMAT!r}")
    model = TrajectoryDenoiser(ModelConfig(**payload["model_config"]), FeatureConfig(**payload["feature_config"]))
    model.load_state_dict(payload["state_dict"])
    model.to(device).eval()
    return model, TrajectoryNormalizer.from_dict(payload["normalization"]), payload["meta"]
