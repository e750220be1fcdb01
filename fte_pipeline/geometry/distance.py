"""Distances between trajectories: (N, 8, 3) x, y, heading in one ego frame, xy only, metres."""

from __future__ import annotations

import numpy as np

DISTANCES = ("ade", "fde", "max")


def pairwise_distance(a: np.ndarray, b: np.ndarray, metric: str = "ade") -> np.ndarray:
    """(N, 8, 3) x (M, 8, 3) -> (N, M) metres.

    ``ade``: mean over the 8 poses of the xy displacement; ``fde``: the displacement at the last pose;
    ``max``: the largest displacement over the 8 poses.
    """
    if metric not in DISTANCES:
        raise ValueError(f"unknown distance metric {metric!r}; choose one of {DISTANCES}")
    a = np.asarray(a, dtype=np.float64)[:, None, :, :2]
    b = np.asarray(b, dtype=np.float64)[None, :, :, :2]
    step = np.linalg.norm(a - b, axis=-1)  # (N, M, 8)
    if metric == "ade":
        return step.mean(axis=-1)
    if metric == "fde":
        return step[..., -1]
    return step.max(axis=-1)
