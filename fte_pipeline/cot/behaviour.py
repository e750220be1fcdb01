"""Meta-behaviour of one trajectory: a ``speed`` and a ``command`` label from the released vocabulary.

Inputs are in the NAVSIM ego rear-axle frame at t0 (metres, radians, seconds).

Speed (from kinematics): the start speed is the logged ego speed at t0; the end speed is the mean
speed over the trajectory's last second (poses 3.0 -> 4.0 s). ``accelerate`` when the end speed exceeds
the start by ``SPEED_DELTA`` (m/s), ``decelerate`` when it falls by as much (braking to a stop included),
else ``keep`` (also a vehicle that stays stopped).

Command, first rule that applies:

1. ``reverse``: the trajectory ends at least ``REVERSE_X`` metres behind t0.
2. ``lane_change_left`` / ``lane_change_right`` (with a heading change under ``TURN_HEADING``; a larger one
   is a turn): the lanes matched along the path move into the left
   (right) neighbour of the lane before (directly, or into a successor of that neighbour), or, where the
   map has no link, into a lane running parallel ``GEOMETRIC_NEIGHBOUR`` metres to that side; without a
   lane match, the end point is offset laterally by at least ``LANE_CHANGE_OFFSET`` from the route
   centreline compared with the start while the heading stays within ``LANE_CHANGE_HEADING`` of it.
3. ``left_turn`` / ``right_turn``: the heading changes by at least ``TURN_HEADING`` radians, or by at
   least ``INTERSECTION_TURN_HEADING`` when the path drives through an intersection.
4. ``yield``: the ego slows to under ``YIELD_SPEED`` m/s (or stays stopped) for a red light on its
   lane or a conflicting pedestrian, cyclist or vehicle ahead.
5. ``straight``: through an intersection with a small heading change.
6. ``lane_follow``: otherwise, following the lane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fte_pipeline.cot.objects import CriticalFacts
from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scene.datatypes import MapData, Scene

SPEED_DELTA = 1.0
REVERSE_X = -1.0
LANE_CHANGE_OFFSET = 2.0
LANE_CHANGE_HEADING = 0.25
GEOMETRIC_NEIGHBOUR = (2.0, 5.5)
TURN_HEADING = 0.6
INTERSECTION_TURN_HEADING = 0.3
YIELD_SPEED = 2.0
STOPPED_SPEED = 0.5


@dataclass
class Kinematics:
    """Speeds of one trajectory, m/s.

    Attributes:
        start_speed: the ego speed at t0 (logged).
        end_speed: mean speed over the last second of the trajectory.
        max_speed: highest 0.5 s segment speed.
        heading_change: final heading, radians (the t0 heading is 0).
        lateral_offset: final y, metres (left positive).
        distance: metres driven by the rear axle.
    """

    start_speed: float
    end_speed: float
    max_speed: float
    heading_change: float
    lateral_offset: float
    distance: float


@dataclass
class MetaBehaviour:
    """The two labels and the facts behind them."""

    speed: str
    command: str
    kinematics: Kinematics
    lane_change_lanes: tuple[int, int] | None = None


def kinematics(scene: Scene, poses: np.ndarray) -> Kinematics:
    """Speed summary of (8, 3) ``poses`` for ``scene``'s ego."""
    full = np.vstack([np.zeros(3), np.asarray(poses, dtype=np.float64)])
    seg = np.linalg.norm(np.diff(full[:, :2], axis=0), axis=-1) / 0.5
    return Kinematics(
        start_speed=float(np.linalg.norm(scene.ego.velocity)),
        end_speed=float(np.linalg.norm(full[-1, :2] - full[-3, :2]) / 1.0),
        max_speed=float(seg.max()),
        heading_change=float(wrap_angle(full[-1, 2])),
        lateral_offset=float(full[-1, 1]),
        distance=float(seg.sum() * 0.5),
    )


def speed_label(kin: Kinematics) -> str:
    delta = kin.end_speed - kin.start_speed
    if delta >= SPEED_DELTA:
        return "accelerate"
    if delta <= -SPEED_DELTA:
        return "decelerate"
    return "keep"


def _nearest_on(line: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, float]:
    """The nearest point of a (P, 2) polyline to ``point`` (2,) and the polyline heading there."""
    if len(line) == 1:
        return line[0], 0.0
    a, ab = line[:-1], np.diff(line, axis=0)
    u = np.clip(((point - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
    foot = a + u[:, None] * ab
    k = int(np.argmin(np.linalg.norm(foot - point, axis=1)))
    return foot[k], float(np.arctan2(ab[k, 1], ab[k, 0]))


def _geometric_side(map_data: MapData, a: int, b: int, pose: np.ndarray) -> str | None:
    """"left"/"right" when lane ``b`` runs parallel to ``a`` one lane (2 - 5.5 m) to that side at ``pose``."""
    if map_data.lane_is_intersection[a] or map_data.lane_is_intersection[b]:
        return None
    fa, ha = _nearest_on(map_data.lane_centerlines[a], pose[:2])
    fb, hb = _nearest_on(map_data.lane_centerlines[b], pose[:2])
    if abs(float(wrap_angle(ha - hb))) > LANE_CHANGE_HEADING:
        return None
    offset = float(-np.sin(ha) * (fb - fa)[0] + np.cos(ha) * (fb - fa)[1])
    if GEOMETRIC_NEIGHBOUR[0] <= abs(offset) <= GEOMETRIC_NEIGHBOUR[1]:
        return "left" if offset > 0 else "right"
    return None


def _lane_change(map_data: MapData, lane_at_time: np.ndarray, poses: np.ndarray) -> tuple[str, tuple[int, int]] | None:
    """("left" | "right", (from lane, to lane)) for the first lane change along the matched lanes.

    A move from lane ``a`` into ``b`` is a change when ``b`` is ``a``'s neighbour on that side (or a
    successor of it, or the neighbour of a successor of ``a``); when ``b`` is not reachable from ``a`` by
    successors and the map has no such link, when ``b`` runs parallel one lane to that side. Moves between
    intersection lanes, and moves the path later undoes (it returns to ``a``), do not count.
    """
    prev = -1
    for k in range(len(lane_at_time)):
        b = int(lane_at_time[k])
        if b < 0:
            continue
        a, prev = prev, b
        if a < 0 or a == b or map_data.lane_is_intersection[a] or map_data.lane_is_intersection[b]:
            continue  # no lane changes inside intersections (parallel connectors are often linked as neighbours)
        if a in set(lane_at_time[k:].tolist()) or b in set(lane_at_time[:k].tolist()):
            continue  # the path drifts back (or this is the way back): no lasting change
        successors = set(map_data.lane_successors[a].tolist())
        side = None
        for name, neighbors in (("left", map_data.lane_left_neighbors), ("right", map_data.lane_right_neighbors)):
            n = int(neighbors[a])
            if (n >= 0 and (b == n or b in set(map_data.lane_successors[n].tolist()))) or any(int(neighbors[x]) == b for x in successors):
                side = name
                break
        if side is None and b not in successors:
            side = _geometric_side(map_data, a, b, poses[k])
        if side is not None:
            return side, (a, b)
    return None


def _route_offset_change(scene: Scene, poses: np.ndarray) -> tuple[float, float] | None:
    """(change of lateral offset from the route centreline, heading error at the end) or None without a route."""
    line = scene.route.centerline
    if line is None or len(line) < 2:
        return None
    out = []
    for pose in (np.zeros(3), poses[-1]):
        d = np.linalg.norm(line[:, :2] - pose[:2], axis=-1)
        k = int(np.argmin(d))
        h = line[k, 2]
        rel = pose[:2] - line[k, :2]
        out.append((float(-np.sin(h) * rel[0] + np.cos(h) * rel[1]), float(wrap_angle(pose[2] - h))))
    return out[1][0] - out[0][0], out[1][1]


def meta_behaviour(scene: Scene, poses: np.ndarray, facts: CriticalFacts) -> MetaBehaviour:
    """Speed and command labels of trajectory ``poses`` (8, 3), using ``facts`` from :func:`objects.analyse`."""
    poses = np.asarray(poses, dtype=np.float64)
    kin = kinematics(scene, poses)
    speed = speed_label(kin)
    lanes = facts.map.lanes if facts.map is not None else None
    in_intersection = facts.map is not None and facts.map.intersection_distance is not None
    change = _lane_change(scene.map, lanes.lane_at_time, facts.path.poses) if lanes is not None and facts.path is not None else None
    if change is None and (lanes is None or len(lanes.sequence) == 0) and abs(kin.heading_change) < TURN_HEADING:
        route = _route_offset_change(scene, poses)
        if route is not None and abs(route[0]) >= LANE_CHANGE_OFFSET and abs(route[1]) <= LANE_CHANGE_HEADING:
            change = ("left" if route[0] > 0 else "right", None)
    held = (facts.map is not None and facts.map.light_state in ("red", "turning_red")) or any(
        o.conflict and o.longitudinal == "ahead" and o.agent_type in ("pedestrian", "bicycle", "vehicle") for o in facts.objects
    )
    slows = kin.end_speed < YIELD_SPEED and (speed == "decelerate" or kin.max_speed < STOPPED_SPEED)
    turning = abs(kin.heading_change) >= TURN_HEADING or (in_intersection and abs(kin.heading_change) >= INTERSECTION_TURN_HEADING)
    if poses[-1, 0] <= REVERSE_X:
        command = "reverse"
    elif change is not None and abs(kin.heading_change) < TURN_HEADING:
        command = f"lane_change_{change[0]}"
    elif turning:
        command = "left_turn" if kin.heading_change > 0 else "right_turn"
    elif slows and held:
        command = "yield"
    elif in_intersection:
        command = "straight"
    else:
        command = "lane_follow"
    return MetaBehaviour(speed, command, kin, change[1] if change is not None and command.startswith("lane_change") else None)
