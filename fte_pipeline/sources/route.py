"""Route and driving command of a scene, in the ego rear-axle frame at t0.

When a source has no planned route, the route is the chain of lanes the logged future follows
(map-matched with a small Viterbi over lanes: emission = lateral distance to a lane centerline with
a heading gate plus a small cost per radian the lane turns, transitions cheap along successors,
dearer for lane changes), extended along the
straightest successors. That is the NAVSIM / OpenScene stand-in for a route (``Route.source =
"gt_future"``). The driving command follows OpenScene's rule: take the route-centerline point
nearest the ego, walk ``COMMAND_LOOKAHEAD_M`` along the centerline, and express that point in the
frame of the nearest point; lateral ``y >= +2 m`` is left, ``y <= -2 m`` right, else straight;
"unknown" when there is no usable route.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fte_pipeline.geometry.se2 import rotate, wrap_angle
from fte_pipeline.scene.datatypes import COMMANDS, MapData, Route

COMMAND_LOOKAHEAD_M = 20.0
COMMAND_LATERAL_M = 2.0
#: a path point matches a lane within this lateral distance (metres) ...
MATCH_DISTANCE_M = 3.5
#: ... and this heading difference (radians).
MATCH_HEADING_RAD = np.pi / 3
#: the route centerline is resampled at this spacing (metres).
CENTERLINE_STEP_M = 1.0
#: successors are followed until the route reaches this far beyond the ego (metres) ...
ROUTE_AHEAD_M = 120.0
#: ... or this many lanes were added.
MAX_EXTENSION_LANES = 30

_OFF_LANE_COST = 50.0  # emission cost of a point that matches no lane
#: emission cost per radian of a lane's total heading change: where a straight lane and a turning
#: lane overlap (the start of an intersection), a path that has not turned yet stays straight.
_COST_PER_TURN_RAD = 0.3
_COST_SUCCESSOR = 0.5
_COST_NEIGHBOR = 3.0
_COST_JUMP = 25.0


@dataclass
class _Segments:
    """All centerline segments of a map: (S, 2) starts, (S, 2) unit directions, (S,) lengths, (S,) owning lane."""

    start: np.ndarray
    direction: np.ndarray
    length: np.ndarray
    lane: np.ndarray

    @classmethod
    def of(cls, m: MapData, lanes: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> "_Segments":
        """Segments of ``lanes`` whose bounding box meets the box [lo, hi] (2,), in lane order."""
        cl = m.lane_centerlines
        lengths = cl.lengths()
        owner = np.repeat(np.arange(len(cl)), lengths)
        is_last = np.zeros(len(cl.values), dtype=bool)
        is_last[cl.offsets[1:][lengths > 0] - 1] = True
        seg = np.flatnonzero(~is_last & np.isin(owner, lanes))
        a, b = cl.values[seg], cl.values[seg + 1]
        near = (np.minimum(a, b) <= hi).all(axis=1) & (np.maximum(a, b) >= lo).all(axis=1)
        seg = seg[near]
        delta = cl.values[seg + 1] - cl.values[seg]
        length = np.linalg.norm(delta, axis=1)
        ok = length > 1e-6
        seg, delta, length = seg[ok], delta[ok], length[ok]
        return cls(cl.values[seg], delta / length[:, None], length, owner[seg])


def _lane_costs(m: MapData, path: np.ndarray, lanes: np.ndarray) -> np.ndarray:
    """(P, L) emission cost of path point p (x, y, heading) on lane ``lanes[l]``: lateral distance or off-lane."""
    seg = _Segments.of(m, lanes, path[:, :2].min(axis=0) - MATCH_DISTANCE_M, path[:, :2].max(axis=0) + MATCH_DISTANCE_M)
    costs = np.full((len(path), len(lanes)), _OFF_LANE_COST)
    if len(seg.lane) == 0:
        return costs
    rel = path[:, None, :2] - seg.start[None]  # (P, S, 2)
    along = np.clip(np.einsum("psk,sk->ps", rel, seg.direction), 0.0, seg.length[None])
    dist = np.linalg.norm(rel - along[..., None] * seg.direction[None], axis=-1)
    seg_heading = np.arctan2(seg.direction[:, 1], seg.direction[:, 0])
    heading_ok = np.abs(wrap_angle(path[:, 2:3] - seg_heading[None])) <= MATCH_HEADING_RAD
    dist = np.where(heading_ok & (dist <= MATCH_DISTANCE_M), dist, _OFF_LANE_COST)
    starts = np.flatnonzero(np.concatenate([[True], np.diff(seg.lane) != 0]))  # segments are grouped by lane
    best = np.minimum.reduceat(dist, starts, axis=1)
    turn = _COST_PER_TURN_RAD * _heading_changes(m, seg.lane[starts])
    costs[:, np.searchsorted(lanes, seg.lane[starts])] = np.where(best < _OFF_LANE_COST, best + turn[None], _OFF_LANE_COST)
    return costs


def _heading_changes(m: MapData, lanes: np.ndarray) -> np.ndarray:
    """(k,) |end heading - start heading| of the centerlines of ``lanes`` (each has >= 2 points), radians."""
    first = m.lane_centerlines.offsets[lanes]
    last = m.lane_centerlines.offsets[lanes + 1] - 1
    v = m.lane_centerlines.values
    d0, d1 = v[first + 1] - v[first], v[last] - v[last - 1]
    return np.abs(wrap_angle(np.arctan2(d1[:, 1], d1[:, 0]) - np.arctan2(d0[:, 1], d0[:, 0])))


def _transition_costs(m: MapData, lanes: np.ndarray) -> np.ndarray:
    """(L, L) cost of moving from lane i to lane j between consecutive path points."""
    n = len(lanes)
    pos = np.full(m.num_lanes, -1, dtype=np.int64)
    pos[lanes] = np.arange(n)
    cost = np.full((n, n), _COST_JUMP)
    for i, lane in enumerate(lanes):
        succ = pos[m.lane_successors[int(lane)]]
        cost[i, succ[succ >= 0]] = _COST_SUCCESSOR
        for nb in (m.lane_left_neighbors[lane], m.lane_right_neighbors[lane]):
            if nb >= 0 and pos[nb] >= 0:
                cost[i, pos[nb]] = _COST_NEIGHBOR
    np.fill_diagonal(cost, 0.0)
    return cost


def match_lanes(m: MapData, path: np.ndarray, allowed: np.ndarray | None = None) -> tuple[list[int], list[int]]:
    """Map-matches a path to a chain of lanes.

    Args:
        m: map in the same frame as ``path``.
        path: (P, 3) x, y, heading samples in time order.
        allowed: optional (k,) lane indices the chain may use (a given route); default all lanes.

    Returns:
        (lanes, first_point): lane indices in travel order (consecutive duplicates removed) and, for
        each, the index of the first path point assigned to it. Empty if no point matches any lane.
    """
    if m.num_lanes == 0 or len(path) == 0:
        return [], []
    lanes = np.arange(m.num_lanes) if allowed is None else np.unique(np.asarray(allowed, dtype=np.int64))
    if len(lanes) == 0:
        return [], []
    emission = _lane_costs(m, path, lanes)
    matched_any = emission < _OFF_LANE_COST
    if not matched_any.any():
        return [], []
    near = matched_any.any(axis=0)
    lanes, emission = lanes[near], emission[:, near]
    trans = _transition_costs(m, lanes)
    score = emission[0].copy()
    back = np.zeros((len(path), len(lanes)), dtype=np.int64)
    for p in range(1, len(path)):
        total = score[:, None] + trans
        back[p] = np.argmin(total, axis=0)
        score = total[back[p], np.arange(len(lanes))] + emission[p]
    state = int(np.argmin(score))
    states = np.empty(len(path), dtype=np.int64)
    for p in range(len(path) - 1, -1, -1):
        states[p] = state
        state = int(back[p, state])
    chain, first = [], []
    for p, s in enumerate(states):
        if not chain or chain[-1] != int(lanes[s]):
            chain.append(int(lanes[s]))
            first.append(p)
    return chain, first


def _heading_change(line: np.ndarray) -> float:
    """|end heading - start heading| of an (n, 2) polyline, radians."""
    if len(line) < 2:
        return 0.0
    d0, d1 = line[1] - line[0], line[-1] - line[-2]
    return float(abs(wrap_angle(np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0]))))


def _arc(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _project(points: np.ndarray, xy: np.ndarray) -> float:
    """Arc length along an (n, 2) polyline of the point nearest ``xy``."""
    if len(points) < 2:
        return 0.0
    a, b = points[:-1], points[1:]
    d = b - a
    seg_len2 = np.maximum((d * d).sum(axis=1), 1e-12)
    t = np.clip(((xy - a) * d).sum(axis=1) / seg_len2, 0.0, 1.0)
    k = int(np.argmin(np.linalg.norm(a + t[:, None] * d - xy, axis=1)))
    return float(_arc(points)[k] + t[k] * np.sqrt(seg_len2[k]))


def _slice(points: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of an (n, 2) polyline between arc lengths s0 <= s1 (endpoints interpolated)."""
    s = _arc(points)
    s0, s1 = max(0.0, s0), min(float(s[-1]), s1)
    if s1 <= s0:
        return np.zeros((0, 2))
    inner = points[(s > s0) & (s < s1)]
    ends = np.stack([np.interp([s0, s1], s, points[:, k]) for k in range(2)], axis=1)
    return np.concatenate([ends[:1], inner, ends[1:]], axis=0)


def _extend(m: MapData, chain: list[int], ahead_m: float, allowed: set[int] | None) -> list[int]:
    """Appends successors of the last lane (the straightest one; only ``allowed`` lanes if given) until ``ahead_m``."""
    out = list(chain)
    seen = set(out)
    length = 0.0
    for _ in range(MAX_EXTENSION_LANES):
        if length >= ahead_m:
            break
        succ = [int(s) for s in m.lane_successors[out[-1]] if int(s) not in seen]
        if allowed is not None:
            succ = [s for s in succ if s in allowed]
        if not succ:
            break
        nxt = min(succ, key=lambda s: (_heading_change(m.lane_centerlines[s]), str(m.lane_ids[s])))
        out.append(nxt)
        seen.add(nxt)
        length += float(_arc(m.lane_centerlines[nxt])[-1])
    return out


def _with_heading(points: np.ndarray) -> np.ndarray:
    """(n, 2) polyline -> (n, 3) x, y, heading (direction of the next segment; the last repeats)."""
    d = np.diff(points, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    heading = np.concatenate([heading, heading[-1:]]) if len(heading) else np.zeros(len(points))
    return np.concatenate([points, wrap_angle(heading)[:, None]], axis=1)


def route_centerline(m: MapData, chain: list[int], first_point: list[int], path: np.ndarray, step_m: float = CENTERLINE_STEP_M) -> np.ndarray:
    """(C, 3) route centerline resampled every ``step_m`` metres, starting at the ego's projection on the first lane.

    Consecutive successor lanes are joined end to start; at a lane change (a non-successor step) the
    previous lane is cut where the path left it and the next one starts where the path joined it.
    """
    def is_successor(a: int, b: int) -> bool:
        return bool(np.any(m.lane_successors[a] == b))

    pieces = []
    for k, lane in enumerate(chain):
        line = m.lane_centerlines[lane]
        if len(line) < 2:
            continue
        s0, s1 = 0.0, float(_arc(line)[-1])
        if k == 0:
            s0 = _project(line, path[0, :2])
        elif not is_successor(chain[k - 1], lane) and k < len(first_point):
            s0 = _project(line, path[first_point[k], :2])
        if k + 1 < len(chain) and not is_successor(lane, chain[k + 1]) and k + 1 < len(first_point):
            s1 = _project(line, path[first_point[k + 1], :2])
        piece = _slice(line, s0, s1)
        if len(piece):
            pieces.append(piece)
    if not pieces:
        return np.zeros((0, 3))
    points = np.concatenate(pieces, axis=0)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-3])
    points = points[keep]
    if len(points) < 2:
        return np.zeros((0, 3))
    s = _arc(points)
    t = np.arange(0.0, s[-1], step_m)
    t = np.append(t, s[-1]) if s[-1] - t[-1] > 1e-6 else t
    resampled = np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)
    return _with_heading(resampled)


def build_route(m: MapData, path: np.ndarray, route_lane_ids: np.ndarray | None = None) -> Route:
    """The route of a scene.

    Args:
        m: the cropped map in the ego t0 frame.
        path: (P, 3) the logged ego poses from t0 onwards (x, y, heading, ego t0 frame), e.g. 10 Hz over 5 s.
        route_lane_ids: lane ids of the source's planned route, or None to derive the route from ``path``.

    Returns:
        ``Route`` with lane ids in travel order and a (C, 3) centerline; ``source`` is "map" for a
        given route, "gt_future" for a derived one. Empty lane ids / centerline when no lane matches.
    """
    allowed = None
    if route_lane_ids is not None:
        wanted = {str(x) for x in route_lane_ids}
        allowed = np.array([i for i, lid in enumerate(m.lane_ids) if str(lid) in wanted], dtype=np.int64)
    source = "gt_future" if route_lane_ids is None else "map"
    chain, first = match_lanes(m, path, allowed)
    if not chain:
        return Route(lane_ids=np.zeros(0, dtype=object), centerline=np.zeros((0, 3)), source=source)
    full = _extend(m, chain, ROUTE_AHEAD_M, None if allowed is None else set(int(a) for a in allowed))
    centerline = route_centerline(m, full, first, path)
    ids = np.empty(len(full), dtype=object)
    ids[:] = [str(m.lane_ids[i]) for i in full]
    return Route(lane_ids=ids, centerline=centerline, source=source)


def driving_command(centerline: np.ndarray) -> np.ndarray:
    """(4,) int8 one-hot NAVSIM command (left, straight, right, unknown) from a (C, 3) route centerline
    in the ego frame (the ego is at the origin).

    Unknown when the centerline is empty, its nearest point is farther than ``MATCH_DISTANCE_M`` from
    the ego, or it does not reach ``COMMAND_LOOKAHEAD_M`` beyond that point.
    """
    one_hot = np.zeros(len(COMMANDS), dtype=np.int8)
    unknown = COMMANDS.index("unknown")
    if len(centerline) < 2:
        one_hot[unknown] = 1
        return one_hot
    xy = centerline[:, :2]
    dist = np.linalg.norm(xy, axis=1)
    j = int(np.argmin(dist))
    s = _arc(xy)
    target_s = s[j] + COMMAND_LOOKAHEAD_M
    if dist[j] > MATCH_DISTANCE_M or target_s > s[-1] + 1e-9:
        one_hot[unknown] = 1
        return one_hot
    target = np.array([np.interp(target_s, s, xy[:, 0]), np.interp(target_s, s, xy[:, 1])])
    lateral = float(rotate(target - xy[j], -centerline[j, 2])[1])
    if lateral >= COMMAND_LATERAL_M:
        one_hot[COMMANDS.index("left")] = 1
    elif lateral <= -COMMAND_LATERAL_M:
        one_hot[COMMANDS.index("right")] = 1
    else:
        one_hot[COMMANDS.index("straight")] = 1
    return one_hot
