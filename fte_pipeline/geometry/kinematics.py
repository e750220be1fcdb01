"""Kinematic comfort measures of ego-frame trajectories.

Trajectories are (N, 8, 3) x, y, heading at 0.5 ... 4.0 s in the ego rear-axle frame at t0 (metres, radians);
the ego at the origin with heading 0 at t0 is prepended, so the first step runs from t0.
"""

from __future__ import annotations

import numpy as np

STEP_S = 0.5


def lateral_acceleration(poses: np.ndarray) -> np.ndarray:
    """(N, 8) |lateral acceleration| over each 0.5 s step from t0, m/s^2: step speed x heading change / 0.5 s
    (the poses' own heading, unwrapped)."""
    p = np.asarray(poses, dtype=np.float64)
    n = len(p)
    xy = np.concatenate([np.zeros((n, 1, 2)), p[:, :, :2]], axis=1)
    heading = np.unwrap(np.concatenate([np.zeros((n, 1)), p[:, :, 2]], axis=1), axis=1)
    speed = np.linalg.norm(np.diff(xy, axis=1), axis=2) / STEP_S
    return np.abs(speed * np.diff(heading, axis=1) / STEP_S)


def rms_lateral_acceleration(poses: np.ndarray) -> np.ndarray:
    """(N,) root mean square over the 8 steps of :func:`lateral_acceleration`, m/s^2."""
    return np.sqrt(np.mean(lateral_acceleration(poses) ** 2, axis=1))
