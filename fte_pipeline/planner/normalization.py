"""Per-channel min-max scaling of (..., 8, 3) ego-frame trajectories to [-1, 1].

v_n = 2 (v - min) / (max - min) - 1 per channel (x, y, heading), as ReCogDrive does. The default box is
ReCogDrive's NAVSIM waypoint box (x -1.57..65.17 m, y -19.68..22.32 m, heading -1.67..1.86 rad), so one
normalised unit is 33.4 m in x, 21 m in y and 1.77 rad; the alternative fits the box to the training
targets (plus a margin). The box is stored in every checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

NAVSIM_MIN = (-1.57, -19.68, -1.67)
NAVSIM_MAX = (65.17, 22.32, 1.86)


@dataclass(frozen=True)
class TrajectoryNormalizer:
    """Min-max box of (x m, y m, heading rad)."""

    low: tuple[float, float, float] = NAVSIM_MIN
    high: tuple[float, float, float] = NAVSIM_MAX

    @classmethod
    def fit(cls, trajectories: np.ndarray, margin: float = 0.1) -> "TrajectoryNormalizer":
        """The per-channel box of (N, 8, 3) ``trajectories`` widened by ``margin`` of its range on both sides."""
        flat = np.asarray(trajectories, dtype=np.float64).reshape(-1, 3)
        lo, hi = flat.min(axis=0), flat.max(axis=0)
        span = np.maximum(hi - lo, 1e-3)
        return cls(tuple(float(v) for v in lo - margin * span), tuple(float(v) for v in hi + margin * span))

    @classmethod
    def named(cls, name: str, trajectories: np.ndarray | None = None) -> "TrajectoryNormalizer":
        """"navsim" (the fixed NAVSIM box) or "fit" (fitted to ``trajectories``)."""
        if name == "navsim":
            return cls()
        if name == "fit":
            if trajectories is None or len(trajectories) == 0:
                raise ValueError("normalization 'fit' needs training trajectories")
            return cls.fit(trajectories)
        raise ValueError(f"unknown normalization {name!r}; expected 'navsim' or 'fit'")

    def _box(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        low = torch.tensor(self.low, dtype=like.dtype, device=like.device)
        high = torch.tensor(self.high, dtype=like.dtype, device=like.device)
        return low, high

    def normalize(self, poses: torch.Tensor) -> torch.Tensor:
        """(..., 3) metres/radians -> normalised units."""
        low, high = self._box(poses)
        return 2.0 * (poses - low) / (high - low) - 1.0

    def denormalize(self, values: torch.Tensor) -> torch.Tensor:
        """(..., 3) normalised units -> metres/radians."""
        low, high = self._box(values)
        return (values + 1.0) * 0.5 * (high - low) + low

    def to_dict(self) -> dict[str, list[float]]:
        return {"low": list(self.low), "high": list(self.high)}

    @classmethod
    def from_dict(cls, data: dict[str, list[float]]) -> "TrajectoryNormalizer":
        return cls(tuple(float(v) for v in data["low"]), tuple(float(v) for v in data["high"]))
