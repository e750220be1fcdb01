"""Kinematic comfort measures of ego-frame trajectories.

Trajectories are (N, 8, 3) x, y, heading at 0.5 ... 4.0 s in the ego rear-axle frame at t0 (metres, radians);
the ego at the origin with heading 0 at t0 is prepended, so the first step runs from t0.
"""

from __future__ import annotations

import numpy as np

STEP_S = 0.5


def steps_from_t0(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 9, 2) positions and (N, 9) unwrapped headings at 0 ... 4 s of (N, 8, 3) poses (the ego at the origin,
    heading 0, first) and the (N, 8) lengths of the 0.5 s steps between them, m."""
    p = np.asarray(poses, dtype=np.float64)
    n = len(p)
    xy = np.concatenate([np.zeros((n, 1, 2)), p[:, :, :2]], axis=1)
    heading = np.unwrap(np.concatenate([np.zeros((n, 1)), p[:, :, 2]], axis=1), axis=1)
    return xy, heading, np.linalg.norm(np.diff(xy, axis=1), axis=2)


def lateral_acceleration(poses: np.ndarray) -> np.ndarray:
    """(N, 8) |lateral acceleration| over each 0.5 s step from t0, m/s^2: step speed x heading change / 0.5 s
    (the poses' own heading, unwrapped)."""
    _, heading, seg = steps_from_t0(poses)
    return np.abs(seg / STEP_S * np.diff(heading, axis=1) / STEP_S)


def peak_lateral_acceleration(poses: np.ndarray) -> np.ndarray:
    """(N,) largest :func:`lateral_acceleration` over the 8 steps, m/s^2."""
    return lateral_acceleration(poses).max(axis=1)


def longitudinal_jerk(poses: np.ndarray) -> np.ndarray:
    """(N, 6) |longitudinal jerk| from the 0.5 s step speeds from t0 (second difference / 0.25 s^2), m/s^3."""
    _, _, seg = steps_from_t0(poses)
    return np.abs(np.diff(seg / STEP_S, n=2, axis=1)) / STEP_S**2


def rms_lateral_acceleration(poses: np.ndarray) -> np.ndarray:
    """(N,) root mean square over the 8 steps of :func:`lateral_acceleration`, m/s^2."""
    return np.sqrt(np.mean(lateral_acceleration(poses) ** 2, axis=1))
