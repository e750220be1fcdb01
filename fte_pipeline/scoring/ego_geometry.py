"""Ego (Chrysler Pacifica, nuPlan ``get_pacifica_parameters``) box geometry in the ego t0 frame."""

from __future__ import annotations

import numba
import numpy as np

WHEEL_BASE = 3.089
HALF_LENGTH = 2.588
HALF_WIDTH = 1.1485
REAR_AXLE_TO_CENTER = 1.461
#: Circumradius of the box around its centre, metres.
CIRCUMRADIUS = float(np.hypot(HALF_LENGTH, HALF_WIDTH))

#: Corner order (nuPlan / PDM): FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER.
FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER = range(5)


@numba.njit(cache=True)
def _ego_coords(poses: np.ndarray) -> np.ndarray:
    cos_h, sin_h = np.empty(poses.shape[0]), np.empty(poses.shape[0])
    for i in range(poses.shape[0]):
        cos_h[i], sin_h[i] = np.cos(poses[i, 2]), np.sin(poses[i, 2])
    return _ego_coords_trig(poses, cos_h, sin_h)


@numba.njit(cache=True)
def _ego_coords_trig(poses: np.ndarray, cos_h: np.ndarray, sin_h: np.ndarray) -> np.ndarray:
    """(Q, 5, 2) box points of (Q, 3) rear-axle poses given their headings' cosines / sines (Q,)."""
    out = np.empty((poses.shape[0], 5, 2))
    for i in range(poses.shape[0]):
        c, s = cos_h[i], sin_h[i]
        x, y = poses[i, 0] + REAR_AXLE_TO_CENTER * c, poses[i, 1] + REAR_AXLE_TO_CENTER * s
        fx, fy, lx, ly = c * HALF_LENGTH, s * HALF_LENGTH, -s * HALF_WIDTH, c * HALF_WIDTH
        out[i, 0, 0], out[i, 0, 1] = x + fx + lx, y + fy + ly
        out[i, 1, 0], out[i, 1, 1] = x - fx + lx, y - fy + ly
        out[i, 2, 0], out[i, 2, 1] = x - fx - lx, y - fy - ly
        out[i, 3, 0], out[i, 3, 1] = x + fx - lx, y + fy - ly
        out[i, 4, 0], out[i, 4, 1] = x, y
    return out


def ego_coords(states: np.ndarray) -> np.ndarray:
    """(..., 5, 2) FL, RL, RR, FR, CENTER of the ego box from rear-axle poses ``states[..., :3]``."""
    states = np.asarray(states, dtype=np.float64)
    lead = states.shape[:-1]
    poses = np.ascontiguousarray(states[..., :3].reshape(-1, 3))
    return _ego_coords(poses).reshape(lead + (5, 2))
