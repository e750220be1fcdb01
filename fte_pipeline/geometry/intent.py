"""The intent a trajectory's geometry shows: left / straight / right from its end pose.

A path (ego rear-axle frame at t0, x forward, y left) turns **left** when, at its end (4.0 s for a
trajectory, the end of the reach for a route branch), its heading has turned by at least
``TURN_RAD`` (0.35 rad, 20 degrees) to the left or it is displaced at least ``LATERAL_M`` (2.0 m,
the NAVSIM command rule's lateral threshold, about half a lane) to the left while not turning
right by ``TURN_RAD``; **right** is the mirror image; anything else is **straight**. A lane change
(heading back near 0, lateral about one lane width) therefore reads as left / right, like NAVSIM's
command. "unknown" agrees with every geometry.
"""

from __future__ import annotations

import numpy as np

from fte_pipeline.geometry.se2 import wrap_angle

#: heading change at the end that makes a turn, radians (20 degrees).
TURN_RAD = 0.35
#: lateral displacement at the end that makes a left / right, metres.
LATERAL_M = 2.0
GEOMETRIC_INTENTS = ("left", "straight", "right")


def geometric_intent(end_poses: np.ndarray) -> np.ndarray:
    """(..., 3) end poses x, y, heading (ego frame) -> (...) object array of "left" / "straight" / "right"."""
    end = np.asarray(end_poses, dtype=np.float64)
    heading = wrap_angle(end[..., 2])
    lateral = end[..., 1]
    left = (heading >= TURN_RAD) | ((lateral >= LATERAL_M) & (heading > -TURN_RAD))
    right = (heading <= -TURN_RAD) | ((lateral <= -LATERAL_M) & (heading < TURN_RAD))
    out = np.full(heading.shape, "straight", dtype=object)
    out[left & ~right] = "left"
    out[right & ~left] = "right"
    return out


def agrees(intents: np.ndarray, end_poses: np.ndarray) -> np.ndarray:
    """(...) bool: each intent label ("unknown" always agrees) matches the geometry of its (..., 3) end pose."""
    intents = np.asarray(intents, dtype=object)
    return (intents == "unknown") | (intents == geometric_intent(end_poses))
