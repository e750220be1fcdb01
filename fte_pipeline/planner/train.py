"""Training loop of the denoiser: eps-prediction MSE on the cosine schedule (T = 100).

x0 is the normalised (8, 3) logged future; t ~ Uniform{0..99}; x_t = sqrt(a_t) x0 + sqrt(1 - a_t) eps;
loss = mean((eps_hat - eps)^2). Augmentations per step: agent-token dropout and command dropout (the
command replaced by "unknown", so that intent means "no command", as in NAVSIM). AdamW with linear warmup and cosine decay, gradient-norm clip 1.0.
Validation uses fixed timesteps and noise (seeded), so its loss curve is comparable across epochs.
"""

from __future__ import annotations

import io
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import numpy as np
import torch

from fte_pipeline.planner.model import TrajectoryDenoiser
from fte_pipeline.planner.normalization import TrajectoryNormalizer
from fte_pipeline.planner.schedule import NUM_TRAIN_TIMESTEPS, cosine_alphas_cumprod, q_sample
from fte_pipeline.scene.datatypes import COMMANDS

SCENE_KEYS = ("ego", "agents", "agent_mask", "lanes", "lane_mask")
UNKNOWN = COMMANDS.index("unknown")


@dataclass(frozen=True)
class TrainSettings:
    """Optimisation settings (see TrainPlannerConfig for their documentation)."""

    epochs: int = 60
    max_minutes: float = 0.0
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    agent_dropout: float = 0.1
    command_dropout: float = 0.1
    noisings: int = 4
    keep_best: bool = True
    seed: int = 0


def diffusion_loss(
    model: TrajectoryDenoiser,
    batch: dict[str, torch.Tensor],
    x0: torch.Tensor,
    t: torch.Tensor,
    eps: torch.Tensor,
    alphas_cumprod: torch.Tensor,
) -> torch.Tensor:
    """MSE between predicted and true eps for (B, 8, 3) normalised ``x0``, m noisings per scene:
    steps ``t`` (B, m) and ``eps`` (B, m, 8, 3) (one scene encoding serves all m)."""
    ctx = model.encode_scene(*(batch[key] for key in SCENE_KEYS))
    xt = q_sample(x0[:, None], t, eps, alphas_cumprod)
    pred = model(xt, t, batch["command"], ctx)
    return torch.mean((pred - eps) ** 2)


def _to_device(data: dict[str, np.ndarray], device: str) -> dict[str, torch.Tensor]:
    return {key: torch.from_numpy(np.asarray(v)).to(device) for key, v in data.items()}


def _take(data: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    return {key: v[idx] for key, v in data.items()}


@torch.no_grad()
def evaluate(
    model: TrajectoryDenoiser, data: dict[str, torch.Tensor], x0: torch.Tensor, seed: int, noisings: int = 4, batch_size: int = 256
) -> float:
    """Mean eps-MSE over ``data`` with seeded timesteps and noise (the same on every call)."""
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    n = x0.shape[0]
    t_all = torch.randint(0, NUM_TRAIN_TIMESTEPS, (n, noisings), generator=gen).to(x0.device)
    eps_all = torch.randn((n, noisings, *x0.shape[1:]), generator=gen).to(x0.device)
    alphas = cosine_alphas_cumprod().to(x0.device)
    total = 0.0
    for start in range(0, n, batch_size):
        sl = slice(start, start + batch_size)
        idx = torch.arange(start, min(start + batch_size, n), device=x0.device)
        loss = diffusion_loss(model, _take(data, idx), x0[sl], t_all[sl], eps_all[sl], alphas)
        total += float(loss) * (idx.numel())
    model.train()
    return total / max(n, 1)


def train_denoiser(
    model: TrajectoryDenoiser,
    normalizer: TrajectoryNormalizer,
    train: dict[str, np.ndarray],
    val: dict[str, np.ndarray] | None,
    settings: TrainSettings,
    device: str = "cpu",
    progress: Callable[[Iterable, int], Iterable] = lambda it, total: it,
) -> dict[str, Any]:
    """Trains ``model`` in place on stacked features (``stack_features`` output incl. ``target``).

    Stops after ``settings.epochs`` epochs or, when ``max_minutes`` > 0, at the first epoch end past it. With
    ``keep_best`` and validation data the weights of the epoch with the lowest validation loss are kept.
    Returns the history: per-epoch ``train_loss`` / ``val_loss``, ``best_epoch``, ``steps``, ``seconds``, ``stopped_by``.
    """
    torch.manual_seed(settings.seed)
    model.to(device).train()
    data = _to_device({k: v for k, v in train.items() if k != "target"}, device)
    x0 = normalizer.normalize(torch.from_numpy(train["target"]).to(device))
    val_data = val_x0 = None
    if val is not None and len(val["target"]):
        val_data = _to_device({k: v for k, v in val.items() if k != "target"}, device)
        val_x0 = normalizer.normalize(torch.from_numpy(val["target"]).to(device))
    n = x0.shape[0]
    if n == 0:
        raise ValueError("no training examples")
    alphas = cosine_alphas_cumprod().to(device)
    gen = torch.Generator().manual_seed(settings.seed)
    steps_per_epoch = max(1, math.ceil(n / settings.batch_size))
    total_steps = steps_per_epoch * settings.epochs
    opt = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay, betas=(0.9, 0.95))

    def lr_at(step: int) -> float:
        if step < settings.warmup_steps:
            return settings.lr * (step + 1) / settings.warmup_steps
        frac = (step - settings.warmup_steps) / max(1, total_steps - settings.warmup_steps)
        return 1e-5 + 0.5 * (settings.lr - 1e-5) * (1 + math.cos(math.pi * min(frac, 1.0)))

    history: dict[str, Any] = {"train_loss": [], "val_loss": [], "steps": 0, "stopped_by": "epochs", "best_epoch": None}
    best: dict[str, torch.Tensor] | None = None
    start = time.perf_counter()
    step = 0
    bar = progress(range(settings.epochs), settings.epochs)
    for _epoch in bar:
        perm = torch.randperm(n, generator=gen).to(device)
        losses = []
        for b in range(steps_per_epoch):
            idx = perm[b * settings.batch_size : (b + 1) * settings.batch_size]
            batch = _take(data, idx)
            if settings.agent_dropout > 0:
                keep = torch.rand(batch["agent_mask"].shape, generator=gen).to(device) >= settings.agent_dropout
                batch["agent_mask"] = batch["agent_mask"] & keep
                batch["agents"] = batch["agents"] * batch["agent_mask"][..., None]
            if settings.command_dropout > 0:  # teaches "unknown" as the command-free marginal
                drop = torch.rand(idx.numel(), generator=gen).to(device) < settings.command_dropout
                batch["command"] = torch.where(drop, torch.full_like(batch["command"], UNKNOWN), batch["command"])
            t = torch.randint(0, NUM_TRAIN_TIMESTEPS, (idx.numel(), settings.noisings), generator=gen).to(device)
            eps = torch.randn((idx.numel(), settings.noisings, *x0.shape[1:]), generator=gen).to(device)
            for group in opt.param_groups:
                group["lr"] = lr_at(step)
            loss = diffusion_loss(model, batch, x0[idx], t, eps, alphas)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            losses.append(float(loss.detach()))
            step += 1
        history["train_loss"].append(float(np.mean(losses)))
        if val_data is not None:
            history["val_loss"].append(evaluate(model, val_data, val_x0, settings.seed + 1, settings.noisings))
            if settings.keep_best and history["val_loss"][-1] <= min(history["val_loss"]):
                history["best_epoch"] = len(history["val_loss"])
                best = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if hasattr(bar, "set_postfix"):
            bar.set_postfix(loss=f"{history['train_loss'][-1]:.4f}", val=f"{history['val_loss'][-1]:.4f}" if history["val_loss"] else "-")
        if settings.max_minutes > 0 and time.perf_counter() - start > settings.max_minutes * 60 and len(history["train_loss"]) < settings.epochs:
            history["stopped_by"] = "max_minutes"
            break
    if best is not None:
        model.load_state_dict(best)
    history["steps"] = step
    history["epochs_run"] = len(history["train_loss"])
    history["seconds"] = round(time.perf_counter() - start, 3)
    model.eval()
    return history


def loss_curve_png(history: dict[str, Any], title: str = "planner training") -> bytes:
    """PNG bytes of the per-epoch train / validation eps-MSE curves (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    epochs = np.arange(1, len(history["train_loss"]) + 1)
    ax.plot(epochs, history["train_loss"], label="train")
    if history.get("val_loss"):
        ax.plot(epochs, history["val_loss"], label="val (held-out logs)")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("eps MSE")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()
