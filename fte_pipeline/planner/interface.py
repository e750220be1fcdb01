"""The planner interface the expansion stage samples through, and our diffusion planner behind it.

Any class with a ``load(checkpoint, device, **sampler_options)`` classmethod and a ``sample`` method as
in :class:`Planner` can be plugged in with ``fte expand --planner my_module:MyPlanner`` (for example a
wrapper around ReCogDrive's planner, for users who have it).

Reproducibility: sample ``i`` of (scene token, intent, noise_scale) under run seed ``s`` is drawn from a
generator seeded with :func:`sample_seed` ``(s, token, intent, noise_scale, i)``; the sampler's every
Gaussian draw for that sample comes from that generator, so a sample does not depend on what else is
in its batch (up to float rounding of batched matrix products).
"""

from __future__ import annotations

import hashlib
import importlib
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import numpy as np
import torch

from fte_pipeline.planner.checkpoint import load_checkpoint
from fte_pipeline.planner.features import scene_features, stack_features
from fte_pipeline.planner.model import TrajectoryDenoiser
from fte_pipeline.planner.normalization import TrajectoryNormalizer
from fte_pipeline.planner.schedule import DDIMSampler, cosine_alphas_cumprod
from fte_pipeline.scene.datatypes import NUM_FUTURE, Scene

PRECISIONS = ("fp32", "bf16")


@runtime_checkable
class Planner(Protocol):
    """A trajectory sampler conditioned on a scene and an intent."""

    def sample(self, scenes: Sequence[Scene], intents: Sequence[str], k: int, noise_scale: float, seeds: np.ndarray) -> np.ndarray:
        """k trajectories per (scene, intent) pair.

        Args:
            scenes: B scenes.
            intents: B ``COMMANDS`` names ("left", "straight", "right", "unknown"), one per scene.
            k: samples per scene.
            noise_scale: multiplier of the sampler's noise standard deviation.
            seeds: (B, k) int64, one generator seed per sample.
        Returns:
            (B, k, 8, 3) float64 x, y, heading at 0.5 ... 4.0 s in the ego rear-axle frame at t0.
        """
        ...


def sample_seed(run_seed: int, token: str, intent: str, noise_scale: float, index: int) -> int:
    """A non-negative int64 seed from sha256 of (run seed, token, intent, noise scale, sample index)."""
    key = f"{int(run_seed)}|{token}|{intent}|{float(noise_scale):g}|{int(index)}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:8], "little") >> 1


def sample_seeds(run_seed: int, token: str, intent: str, noise_scale: float, k: int) -> np.ndarray:
    """(k,) int64 seeds of samples 0 .. k-1."""
    return np.array([sample_seed(run_seed, token, intent, noise_scale, i) for i in range(k)], dtype=np.int64)


def polynomial_projection(degree: int) -> np.ndarray:
    """(8, 8) least-squares projection of values at the 8 waypoints (0.5 ... 4.0 s) onto the polynomials
    tau, tau^2 ... tau^degree of tau = t / 4 s (zero at t0): ``Q Q^T`` with Q their orthonormalised columns."""
    if not 1 <= degree <= NUM_FUTURE:
        raise ValueError(f"degree must be in 1..{NUM_FUTURE}, got {degree}")
    tau = np.arange(1, NUM_FUTURE + 1) / NUM_FUTURE
    q, _ = np.linalg.qr(tau[:, None] ** np.arange(1, degree + 1)[None])
    return q @ q.T


def smooth_projection(num_basis: int) -> torch.Tensor:
    """(8, 8) float32 map of white per-waypoint noise onto smooth noise: ``sqrt(8 / m)`` x
    :func:`polynomial_projection` (m = ``num_basis``).

    Applied along the time axis of standard normals it gives noise that is a polynomial of degree m in time,
    zero at t0 (the trajectory starts at the ego), with a mean per-waypoint variance of 1 (like the white
    draws it replaces), so its jerk is bounded by the m-th derivative of the basis instead of growing with
    every waypoint's independent jump.
    """
    return torch.from_numpy(np.sqrt(NUM_FUTURE / num_basis) * polynomial_projection(num_basis)).float()


def draw_noise(seeds: np.ndarray, num_draws: int, device: str | torch.device = "cpu", smooth_basis: int = 0) -> torch.Tensor:
    """(B, k) seeds -> (B, k, num_draws, 8, 3) float32 standard normals, one CPU generator per sample;
    ``smooth_basis`` m > 0 maps each draw's time axis through :func:`smooth_projection` (m) (same generator draws)."""
    seeds = np.asarray(seeds, dtype=np.int64)
    gen = torch.Generator()
    out = torch.empty(seeds.size, num_draws, NUM_FUTURE, 3)
    for i, s in enumerate(seeds.reshape(-1).tolist()):
        gen.manual_seed(int(s))
        torch.randn((num_draws, NUM_FUTURE, 3), generator=gen, out=out[i])
    if smooth_basis:
        out = torch.einsum("ij,ndjc->ndic", smooth_projection(smooth_basis), out)
    return out.view(*seeds.shape, num_draws, NUM_FUTURE, 3).to(device)


class DiffusionPlanner:
    """Our conditional DDIM trajectory planner (see :mod:`fte_pipeline.planner.model`)."""

    def __init__(
        self, model: TrajectoryDenoiser, normalizer: TrajectoryNormalizer, sampler: DDIMSampler | None = None, device: str = "cpu",
        precision: str = "fp32",
    ):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.model = model.to(device).eval()
        self.normalizer = normalizer
        self.sampler = sampler or DDIMSampler()
        self.device = device
        self.precision = precision
        self.alphas_cumprod = cosine_alphas_cumprod()

    @classmethod
    def load(cls, checkpoint: str, device: str = "cpu", precision: str = "fp32", **sampler_options: Any) -> "DiffusionPlanner":
        """From a train-planner checkpoint; ``sampler_options`` are :class:`DDIMSampler` fields.

        ``precision`` "bf16" runs the network under bfloat16 autocast (about 1.7x faster on CPUs with
        AVX512-BF16; trajectories differ from "fp32" by up to a few decimetres).
        """
        model, normalizer, _ = load_checkpoint(checkpoint, device)
        return cls(model, normalizer, DDIMSampler(**sampler_options), device, precision)

    def features(self, scenes: Sequence[Scene], intents: Sequence[str]) -> dict[str, torch.Tensor]:
        """Batched model inputs for (scene, intent) pairs; raises FeatureError naming a bad scene."""
        feats = stack_features([scene_features(s, self.model.feature_cfg, command=i) for s, i in zip(scenes, intents)])
        return {key: torch.from_numpy(v).to(self.device) for key, v in feats.items() if key != "target"}

    def _run_chain(self, feats: dict[str, torch.Tensor], chain: Callable[[Callable[[torch.Tensor, int], torch.Tensor]], torch.Tensor]) -> torch.Tensor:
        """Encodes the scenes once and runs ``chain(denoise)`` (a reverse chain) -> metres/radians (float32)."""
        command = feats["command"]
        b = command.shape[0]
        with torch.autocast(torch.device(self.device).type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            ctx = self.model.encode_scene(feats["ego"], feats["agents"], feats["agent_mask"], feats["lanes"], feats["lane_mask"])

            def denoise(x: torch.Tensor, t: int) -> torch.Tensor:
                return self.model(x, torch.full((b,), t, dtype=torch.long, device=x.device), command, ctx).float()

            x = chain(denoise)
        return self.normalizer.denormalize(x.float())

    @torch.inference_mode()
    def sample_features(self, feats: dict[str, torch.Tensor], noise: torch.Tensor, noise_scale: float) -> torch.Tensor:
        """Features of B groups and (B, k, steps + 1, 8, 3) noise -> (B, k, 8, 3) metres/radians (float32)."""
        return self._run_chain(feats, lambda denoise: self.sampler.sample(denoise, noise, noise_scale, self.alphas_cumprod))

    @torch.inference_mode()
    def refine_features(
        self, feats: dict[str, torch.Tensor], anchors: np.ndarray, start: int, noise_scale: float, seeds: np.ndarray,
        smooth_basis: int = 0,
    ) -> np.ndarray:
        """Truncated diffusion from anchors (:meth:`DDIMSampler.sample_from`).

        Args:
            feats: features of B (scene, intent) groups (:meth:`features`).
            anchors: (B, k, 8, 3) metres / radians, ego frame.
            start: DDIM step index the anchors are noised to (2 of 5: from t = 40).
            noise_scale: multiplier of the anchor noise and the injected noise std.
            seeds: (B, k) one generator seed per sample.
            smooth_basis: 0: white noise per waypoint; m > 0: smooth noise, degree-m polynomials in time
                (:func:`smooth_projection`).
        Returns:
            (B, k, 8, 3) float64 trajectories.
        """
        seeds = np.asarray(seeds, dtype=np.int64)
        anchors = np.asarray(anchors, dtype=np.float64)
        if anchors.shape[:2] != seeds.shape or anchors.shape[2:] != (NUM_FUTURE, 3):
            raise ValueError(f"anchors {anchors.shape} and seeds {seeds.shape} must be (B, k, 8, 3) and (B, k)")
        noise = draw_noise(seeds, self.sampler.num_steps - start + 1, self.device, smooth_basis)
        x0 = self.normalizer.normalize(torch.as_tensor(anchors, dtype=torch.float32, device=self.device))
        out = self._run_chain(feats, lambda denoise: self.sampler.sample_from(denoise, x0, start, noise, noise_scale, self.alphas_cumprod))
        return out.double().cpu().numpy()

    def sample(self, scenes: Sequence[Scene], intents: Sequence[str], k: int, noise_scale: float, seeds: np.ndarray) -> np.ndarray:
        seeds = np.asarray(seeds, dtype=np.int64)
        if seeds.shape != (len(scenes), k):
            raise ValueError(f"seeds must have shape ({len(scenes)}, {k}), got {seeds.shape}")
        if len(intents) != len(scenes):
            raise ValueError(f"got {len(intents)} intents for {len(scenes)} scenes")
        noise = draw_noise(seeds, self.sampler.num_steps + 1, self.device)
        out = self.sample_features(self.features(scenes, intents), noise, noise_scale)
        return out.double().cpu().numpy()


def load_planner(spec: str, checkpoint: str, device: str = "cpu", **sampler_options: Any) -> Planner:
    """``spec`` "" (our DiffusionPlanner) or "module:Class" whose ``load(checkpoint, device, **options)`` builds a Planner."""
    if not spec:
        return DiffusionPlanner.load(checkpoint, device, **sampler_options)
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"planner {spec!r}: expected 'module:Class'")
    cls = getattr(importlib.import_module(module), attr, None)
    if cls is None or not hasattr(cls, "load"):
        raise ValueError(f"planner {spec!r}: {module} has no class {attr} with a load(checkpoint, device, **options) classmethod")
    planner = cls.load(checkpoint, device, **sampler_options)
    if not isinstance(planner, Planner):
        raise TypeError(f"planner {spec!r}: {type(planner).__name__} has no sample(scenes, intents, k, noise_scale, seeds) method")
    return planner
