"""Cosine noise schedule (T = 100), forward noising and the DDIM sampler with a scaled noise std.

Notation: a_t = alpha-bar_t (cumulative product), x_t = sqrt(a_t) x0 + sqrt(1 - a_t) eps.

DDIM step from t to t' (a = a_t, a' = a_t'), eta = 1 by default:

1. eps_hat = model(x_t, t); x0_hat = (x_t - sqrt(1 - a) eps_hat) / sqrt(a), clamped to +-``x0_clip``;
   eps_hat is re-derived from the clamped x0_hat.
2. sigma = eta sqrt((1 - a') / (1 - a) (1 - a / a')); mean = sqrt(a') x0_hat + sqrt(max(0, 1 - a' - sigma^2)) eps_hat.
3. std = max(sigma, ``min_std``); z ~ N(0, I) clamped to +-``noise_clip``;
   x_t' = mean + noise_scale * std * z.

``noise_scale`` multiplies only the injected noise standard deviation; the mean is unchanged (the
"scale the std of the Gaussian noise injected in the reverse steps" of Curious-VLA, applied the way
ReCogDrive's sampler draws it: ``mean + std * z``). With ``scale_initial_noise`` (default) the initial
latent x_T = noise_scale * z_T is scaled as well, so ``noise_scale = 0`` gives one deterministic trajectory per scene and intent; without
it, x_T ~ N(0, I) always. Timesteps use "leading" spacing: 5 steps give [80, 60, 40, 20, 0]. After the
loop x is clamped to +-``x0_clip``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

NUM_TRAIN_TIMESTEPS = 100


def cosine_alphas_cumprod(num_timesteps: int = NUM_TRAIN_TIMESTEPS, s: float = 0.008) -> torch.Tensor:
    """(T,) float64 alpha-bar of the iDDPM cosine schedule with betas clipped to 0.999."""

    def f(t: float) -> float:
        return math.cos((t / num_timesteps + s) / (1 + s) * math.pi / 2) ** 2

    betas = torch.tensor([min(1 - f(i + 1) / f(i), 0.999) for i in range(num_timesteps)], dtype=torch.float64)
    return torch.cumprod(1.0 - betas, dim=0)


def q_sample(x0: torch.Tensor, t: torch.Tensor, eps: torch.Tensor, alphas_cumprod: torch.Tensor) -> torch.Tensor:
    """Forward noising of (B, ..., 8, 3) ``x0`` at integer steps ``t`` (B,) or (B, m); ``eps`` has the broadcast shape."""
    a = alphas_cumprod.to(x0.device, x0.dtype)[t].view(*t.shape, *([1] * (eps.dim() - t.dim())))
    return a.sqrt() * x0 + (1 - a).sqrt() * eps


def ddim_timesteps(num_steps: int, num_train: int = NUM_TRAIN_TIMESTEPS) -> list[int]:
    """Leading spacing, descending: 5 steps of T=100 -> [80, 60, 40, 20, 0]."""
    if not 1 <= num_steps <= num_train:
        raise ValueError(f"num_steps must be in 1..{num_train}, got {num_steps}")
    stride = num_train // num_steps
    return [i * stride for i in range(num_steps)][::-1]


@dataclass(frozen=True)
class DDIMSampler:
    """DDIM with eta, x0 clipping, a noise clip, a std floor and a noise scale (see the module docstring)."""

    num_steps: int = 5
    eta: float = 1.0
    x0_clip: float = 1.0
    noise_clip: float = 1.0
    min_std: float = 1e-4
    scale_initial_noise: bool = True

    def sample(
        self,
        denoise: Callable[[torch.Tensor, int], torch.Tensor],
        noise: torch.Tensor,
        noise_scale: float,
        alphas_cumprod: torch.Tensor,
    ) -> torch.Tensor:
        """Runs the reverse chain.

        Args:
            denoise: (x_t (B, k, 8, 3), t) -> predicted eps, same shape.
            noise: (B, k, num_steps + 1, 8, 3) standard normal draws: index 0 is the initial latent,
                index i + 1 the injected noise of step i.
            noise_scale: multiplier of the injected noise std (>= 0).
        Returns:
            (B, k, 8, 3) normalised trajectories in [-x0_clip, x0_clip].
        """
        ac, steps = self._schedule(noise_scale, alphas_cumprod)
        x = noise[:, :, 0] * (noise_scale if self.scale_initial_noise else 1.0)
        return self._reverse(denoise, x, steps, noise[:, :, 1:], noise_scale, ac)

    def sample_from(self, denoise: Callable[[torch.Tensor, int], torch.Tensor], x0: torch.Tensor, start: int, noise: torch.Tensor,
                    noise_scale: float, alphas_cumprod: torch.Tensor) -> torch.Tensor:
        """Truncated chain (DiffusionDrive): noises ``x0`` to DDIM step ``start`` and denoises the rest.

        Args:
            x0: (B, k, 8, 3) normalised anchors.
            start: index into the DDIM timesteps (0: the full chain from t = 80 of 5 steps; 2: from t = 40).
            noise: (B, k, num_steps - start + 1, 8, 3) standard normals: index 0 noises the anchor
                (``x_t = sqrt(a_t) x0 + sqrt(1 - a_t) noise_scale z``), index i + 1 is step i's injected noise.
        Returns:
            (B, k, 8, 3) normalised trajectories in [-x0_clip, x0_clip].
        """
        ac, steps = self._schedule(noise_scale, alphas_cumprod)
        if not 0 <= start < len(steps):
            raise ValueError(f"start must be in 0..{len(steps) - 1}, got {start}")
        steps = steps[start:]
        a = ac[steps[0]]
        x = math.sqrt(a) * x0.clamp(-self.x0_clip, self.x0_clip) + math.sqrt(1 - a) * noise_scale * noise[:, :, 0]
        return self._reverse(denoise, x, steps, noise[:, :, 1:], noise_scale, ac)

    def _schedule(self, noise_scale: float, alphas_cumprod: torch.Tensor) -> tuple[list[float], list[int]]:
        if noise_scale < 0:
            raise ValueError(f"noise_scale must be >= 0, got {noise_scale}")
        ac = alphas_cumprod.double().tolist()
        return ac, ddim_timesteps(self.num_steps, len(ac))

    def _reverse(
        self, denoise: Callable[[torch.Tensor, int], torch.Tensor], x: torch.Tensor, steps: list[int], noise: torch.Tensor,
        noise_scale: float, ac: list[float],
    ) -> torch.Tensor:
        """Reverse steps ``steps`` from x at ``steps[0]``; ``noise[:, :, i]`` is step i's draw."""
        for i, t in enumerate(steps):
            a_prev = ac[steps[i + 1]] if i + 1 < len(steps) else 1.0
            x = self.step(x, denoise(x, t), ac[t], a_prev, noise[:, :, i], noise_scale)
        return x.clamp(-self.x0_clip, self.x0_clip)

    def step(self, x: torch.Tensor, eps: torch.Tensor, a: float, a_prev: float, z: torch.Tensor, noise_scale: float) -> torch.Tensor:
        """One reverse step x_t -> x_t' given predicted ``eps``, alpha-bars ``a``, ``a_prev`` and draws ``z``."""
        x0 = ((x - math.sqrt(1 - a) * eps) / math.sqrt(a)).clamp(-self.x0_clip, self.x0_clip)
        eps = (x - math.sqrt(a) * x0) / math.sqrt(1 - a)
        sigma = self.eta * math.sqrt(max((1 - a_prev) / (1 - a) * (1 - a / a_prev), 0.0))
        mean = math.sqrt(a_prev) * x0 + math.sqrt(max(0.0, 1 - a_prev - sigma**2)) * eps
        std = max(sigma, self.min_std)
        if self.noise_clip > 0:
            z = z.clamp(-self.noise_clip, self.noise_clip)
        return mean + (noise_scale * std) * z
