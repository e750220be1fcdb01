"""Ego (Chrysler Pacifica, nuPlan ``get_pacifica_parameters``) box geometry in the ego t0 frame."""

from __future__ import annotations

import numpy as np

WHEEL_BASE = 3.089
HALF_LENGTH = 2.588
HALF_WIDTH = 1.1485
REAR_AXLE_TO_CENTER = 1.461
#: Circumradius of the box around its centre, metres.
CIRCUMRADIUS = float(np.hypot(HALF_LENGTH, HALF_WIDTH))

#: Corner order (nuPlan / PDM): FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER.
FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER = range(5)


def box_corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray, half_length, half_width) -> np.ndarray:
    """(..., 4, 2) FL, RL, RR, FR corners of boxes centred at (x, y) with ``heading``."""
    c, s = np.cos(heading), np.sin(heading)
    fx, fy = c * half_length, s * half_length
    lx, ly = -s * half_width, c * half_width
    out = np.empty(np.shape(x) + (4, 2))
    out[..., 0, 0] = x + fx + lx
    out[..., 0, 1] = y + fy + ly
    out[..., 1, 0] = x - fx + lx
    out[..., 1, 1] = y - fy + ly
    out[..., 2, 0] = x - fx - lx
    out[..., 2, 1] = y - fy - ly
    out[..., 3, 0] = x + fx - lx
    out[..., 3, 1] = y + fy - ly
    return out


def ego_coords(states: np.ndarray) -> np.ndarray:
    """(..., 5, 2) FL, RL, RR, FR, CENTER of the ego box from rear-axle poses ``states[..., :3]``."""
    x, y, h = states[..., 0], states[..., 1], states[..., 2]
    cx = x + REAR_AXLE_TO_CENTER * np.cos(h)
    cy = y + REAR_AXLE_TO_CENTER * np.sin(h)
    out = np.empty(np.shape(x) + (5, 2))
    out[..., :4, :] = box_corners(cx, cy, h, HALF_LENGTH, HALF_WIDTH)
    out[..., 4, 0] = cx
    out[..., 4, 1] = cy
    return out
