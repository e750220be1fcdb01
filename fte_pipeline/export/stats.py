"""Per-step normalization statistics over training trajectories (the released ``{"mean", "std", "num_points"}``).

Trajectories are (N, 8, 3) x, y, heading at 0.5 ... 4.0 s in the ego rear-axle frame at t0 (metres, radians).
"""

from __future__ import annotations

import numpy as np

from fte_pipeline.scene.trajectory_text import NUM_STEPS, TrajectoryStats


def compute_stats(poses: np.ndarray, ddof: int = 0, min_std: float = 1e-3) -> TrajectoryStats:
    """Per-step, per-dimension mean and standard deviation of (N, 8, 3) trajectories.

    Args:
        poses: (N, 8, 3) finite trajectories, N >= 1 (N > ddof).
        ddof: delta degrees of freedom of the standard deviation (0: population std).
        min_std: floor on every std entry (metres / radians) so z-scores stay finite for tiny or constant sets.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (NUM_STEPS, 3):
        raise ValueError(f"poses must be (N, 8, 3), got {poses.shape}")
    if len(poses) <= ddof:
        raise ValueError(f"need more than ddof={ddof} trajectories to compute statistics, got {len(poses)}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses contain non-finite values")
    std = np.maximum(poses.std(axis=0, ddof=ddof), min_std)
    return TrajectoryStats(mean=poses.mean(axis=0), std=std, num_points=len(poses))
