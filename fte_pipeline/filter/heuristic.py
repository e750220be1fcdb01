"""Model-free challenging-scene rules: the embedded default "VLM" of the filter stage.

It answers the paper's question from the vector map and the agents instead of pixels, in the same output
schema (so the same parser reads it). Everything is in the ego rear-axle frame at t0 (x forward, y left),
metres, radians, seconds. The feasible maneuvers it considers:

* **Lane keeping** along the ego lane (the lane whose centreline passes within ``lane_match_m`` of the
  rear axle with a heading within ``heading_tol`` of the ego's), described by where it leads.
* **Lane changes** to the left/right neighbour (same direction, a vehicle lane, not inside an
  intersection; where the map has no neighbour link, a parallel same-direction lane 2-5.5 m to that side), allowed only if the ego lane's boundary on that side is not solid where it is marked (for mixed marks such as DASH_SOLID the
  component nearer to the ego decides: the second word for the left boundary, the first for the right),
  and only if the space beside the ego in that lane is free: no object whose box overlaps
  ``[rear - gap, front + gap]`` longitudinally within ``lane_half_width_m`` of the neighbour's centreline,
  with ``gap = side_gap_m + speed * side_gap_s``, now and at each of ``side_times_s`` ahead when objects
  keep their t0 velocity and the ego its speed (a fast car closing from behind blocks the change).
* **Branches**: successors that split within the look-ahead distance ``max(speed * horizon_s,
  min_lookahead_m)`` (the next 4 s of travel; a minimum so a car waiting at a junction still sees it),
  each classified by its heading change (> ``turn_angle`` left, < -``turn_angle`` right, else straight);
  a branch whose connector has a red light at t0 is not immediately executable and gives
  "stop at the red light" instead. Intersections ahead within the look-ahead are reported in the summary.

A scene is challenging (NON_LANE_KEEPING_INTENT: Yes) when at least two distinct maneuvers are feasible,
i.e. the ego has a real choice; "stop at the red light" is lane keeping, not a choice.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fte_pipeline.filter.prompt import format_answer
from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, MapData, Scene

_BAD_LANE_TYPES = ("BIKE", "BUS", "PEDESTRIAN", "SIDEWALK")


@dataclass
class HeuristicParams:
    """Thresholds of the rules (metres, seconds, radians)."""

    horizon_s: float = 4.0
    min_lookahead_m: float = 10.0
    lane_match_m: float = 2.5
    heading_tol: float = 0.8
    lane_half_width_m: float = 1.75
    side_gap_m: float = 4.0
    side_gap_s: float = 1.0
    side_times_s: tuple[float, ...] = (0.0, 1.0, 2.0)
    turn_angle: float = 0.5
    nearby_m: float = 50.0


@dataclass
class SceneAnalysis:
    """What the rules found in one scene.

    Attributes:
        speed: ego speed at t0, m/s.
        lookahead_m: distance searched ahead along the lanes.
        ego_lane: index of the ego lane, None when the ego is not on a mapped lane.
        lane_changes: side ("left"/"right") -> feasible; sides without a neighbour lane are absent.
        lane_change_reasons: side -> why a lane change is not feasible.
        branch_distance_m: distance ahead of the first branching point within the look-ahead, else None.
        branch_maneuvers: maneuver classes ("left"/"straight"/"right") of the executable branches.
        red_light_ahead: a connector on the way ahead is red at t0.
        intersection_distance_m: distance to the first intersection lane ahead (0 inside), else None.
        intents: the plausible intent phrases, lane keeping first.
        num_maneuvers: distinct feasible maneuvers (lane keeping variants count once).
    """

    speed: float
    lookahead_m: float
    ego_lane: int | None
    lane_changes: dict[str, bool] = field(default_factory=dict)
    lane_change_reasons: dict[str, str] = field(default_factory=dict)
    branch_distance_m: float | None = None
    branch_maneuvers: list[str] = field(default_factory=list)
    red_light_ahead: bool = False
    intersection_distance_m: float | None = None
    intents: list[str] = field(default_factory=list)
    num_maneuvers: int = 1

    @property
    def challenging(self) -> bool:
        return self.num_maneuvers >= 2


def _wrap(angle: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class _LaneGeometry:
    """Per lane (M,): nearest distance / point / heading to the rear axle, arc length there, length, end heading."""

    distance: np.ndarray
    nearest: np.ndarray
    heading: np.ndarray
    s_nearest: np.ndarray
    length: np.ndarray
    end_heading: np.ndarray


def lane_geometry(m: MapData) -> _LaneGeometry:
    """Vectorised nearest-point geometry of every lane centreline to the origin (the ego rear axle)."""
    n = m.num_lanes
    pts, offsets = m.lane_centerlines.values, m.lane_centerlines.offsets
    geo = _LaneGeometry(
        distance=np.full(n, np.inf), nearest=np.zeros((n, 2)), heading=np.zeros(n), s_nearest=np.zeros(n),
        length=np.zeros(n), end_heading=np.zeros(n),
    )
    if len(pts) < 2:
        return geo
    starts = np.arange(len(pts) - 1)
    starts = starts[~np.isin(starts, offsets[1:] - 1)]  # a segment never spans two lanes
    if len(starts) == 0:
        return geo
    lane = np.searchsorted(offsets, starts, side="right") - 1
    a, d = pts[starts], pts[starts + 1] - pts[starts]
    seg_len = np.linalg.norm(d, axis=1)
    t = np.clip(-(a * d).sum(1) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
    proj = a + t[:, None] * d
    dist = np.linalg.norm(proj, axis=1)
    seg_heading = np.arctan2(d[:, 1], d[:, 0])
    cum = np.cumsum(seg_len)
    lane_first = np.searchsorted(lane, np.arange(n), side="left")
    lane_last = np.searchsorted(lane, np.arange(n), side="right") - 1
    has = lane_last >= lane_first
    before = np.concatenate([[0.0], cum])[lane_first]
    s_seg = cum - seg_len - before[lane] + t * seg_len
    order = np.lexsort((dist, lane))
    _, first = np.unique(lane[order], return_index=True)
    best = order[first]
    idx = lane[best]
    geo.distance[idx], geo.nearest[idx], geo.heading[idx], geo.s_nearest[idx] = dist[best], proj[best], seg_heading[best], s_seg[best]
    geo.length = np.bincount(lane, weights=seg_len, minlength=n)
    geo.end_heading[has] = seg_heading[lane_last[has]]
    return geo


def mark_crossable(mark: str, side: str) -> bool:
    """Whether the ego may cross its lane boundary of type ``mark`` on ``side`` ("left"/"right").

    Dashed / broken lines are crossable, solid ones and road edges are not, unmarked or unknown ones are
    (the neighbour link alone decides). Mixed marks: the component nearer to the ego decides.
    """
    words = str(mark).upper().replace("-", "_").split("_")
    if any(w in ("EDGE", "CURB", "BOUNDARY") for w in words):
        return False
    styles = [w for w in words if w in ("SOLID", "DASH", "DASHED", "BROKEN", "DOTTED")]
    if not styles:
        return True
    near = styles[-1] if (len(styles) > 1 and side == "left") else styles[0]
    return near != "SOLID"


def _usable_lane(m: MapData, i: int) -> bool:
    return 0 <= i < m.num_lanes and not any(b in str(m.lane_types[i]).upper() for b in _BAD_LANE_TYPES)


def _same_direction(geo: _LaneGeometry, a: int, b: int, params: HeuristicParams) -> bool:
    """Lanes ``a`` and ``b`` run the same way where they pass the ego (headings within ``heading_tol``)."""
    return bool(np.isfinite(geo.distance[b]) and abs(float(_wrap(geo.heading[a] - geo.heading[b]))) <= params.heading_tol)


def neighbor_lane(m: MapData, geo: _LaneGeometry, lane: int, side: str, params: HeuristicParams) -> int:
    """The same-direction lane on ``side`` of ``lane`` beside the ego, -1 if none.

    The map's neighbour link when it has one (oncoming lanes, which some maps link too, are rejected);
    otherwise a parallel same-direction lane whose nearest point to the rear axle lies beside it
    (|x| < 3 m) 2..5.5 m to that side of ``lane``'s (for maps without neighbour links)."""
    linked = int((m.lane_left_neighbors if side == "left" else m.lane_right_neighbors)[lane])
    if linked >= 0:
        return linked if _same_direction(geo, lane, linked, params) else -1
    sign = 1.0 if side == "left" else -1.0
    lateral = sign * (geo.nearest[:, 1] - geo.nearest[lane, 1])
    ok = (
        np.isfinite(geo.distance)
        & (np.abs(geo.nearest[:, 0]) < 3.0)
        & (lateral > 2.0)
        & (lateral < 5.5)
        & (np.abs(_wrap(geo.heading - geo.heading[lane])) < 0.3)
        & ~m.lane_is_intersection
    )
    ok[lane] = False
    found = np.flatnonzero(ok)
    return int(found[np.argmin(lateral[found])]) if len(found) else -1


def _check_indices(scene: Scene) -> None:
    m = scene.map
    for name, values in (
        ("map.lane_successors", m.lane_successors.values),
        ("map.lane_left_neighbors", m.lane_left_neighbors),
        ("map.lane_right_neighbors", m.lane_right_neighbors),
    ):
        if len(values) and (values.max() >= m.num_lanes or values.min() < -1):
            raise ValueError(f"scene {scene.token}: field {name} holds a lane index outside [-1, {m.num_lanes})")


def _side_is_free(scene: Scene, lane_y: float, params: HeuristicParams, speed: float) -> bool:
    agents = scene.agents
    if len(agents) == 0:
        return True
    valid = agents.valid[:, AGENT_T0_INDEX]
    xy = agents.poses[valid, AGENT_T0_INDEX, :2]
    vel = np.nan_to_num(agents.velocities[valid, AGENT_T0_INDEX])
    half_len = 0.5 * agents.sizes[valid, 0]
    half_wid = 0.5 * agents.sizes[valid, 1]
    ego_len = float(scene.ego.size[0])
    centre = scene.ego.rear_axle_to_center
    gap = params.side_gap_m + speed * params.side_gap_s
    front, rear = centre + 0.5 * ego_len + gap, centre - 0.5 * ego_len - gap
    for tau in params.side_times_s:  # constant-velocity look at the gap, relative to the ego at its speed
        x = xy[:, 0] + (vel[:, 0] - speed) * tau
        y = xy[:, 1] + vel[:, 1] * tau
        lateral = np.abs(y - lane_y) < params.lane_half_width_m + half_wid
        longitudinal = (x - half_len < front) & (x + half_len > rear)
        if np.any(lateral & longitudinal):
            return False
    return True


def _red_lanes(scene: Scene) -> set[str]:
    tl = scene.traffic_lights
    if len(tl.lane_ids) == 0:
        return set()
    return {str(lane_id) for lane_id, red in zip(tl.lane_ids, tl.is_red[:, 0]) if red}


def _turn_class(delta: float, turn_angle: float) -> str:
    return "left" if delta > turn_angle else "right" if delta < -turn_angle else "straight"


def analyze_scene(scene: Scene, params: HeuristicParams | None = None) -> SceneAnalysis:
    """Applies the rules to one scene (see the module docstring)."""
    params = params or HeuristicParams()
    _check_indices(scene)
    m = scene.map
    speed = float(np.linalg.norm(scene.ego.velocity))
    lookahead = max(speed * params.horizon_s, params.min_lookahead_m)
    out = SceneAnalysis(speed=speed, lookahead_m=lookahead, ego_lane=None)
    geo = lane_geometry(m)
    candidates = np.flatnonzero((geo.distance <= params.lane_match_m) & (np.abs(_wrap(geo.heading)) <= params.heading_tol))
    if len(candidates) == 0:
        out.intents = ["continue straight"]
        return out
    ego = int(candidates[np.argmin(geo.distance[candidates])])
    out.ego_lane = ego

    for side, marks in (("left", m.lane_left_marks), ("right", m.lane_right_marks)):
        nb = neighbor_lane(m, geo, ego, side, params)
        if nb < 0:
            continue
        if m.lane_is_intersection[ego]:
            out.lane_changes[side], out.lane_change_reasons[side] = False, "lanes are not changed inside an intersection"
        elif not _usable_lane(m, nb):
            out.lane_changes[side], out.lane_change_reasons[side] = False, f"the {side} lane is a {m.lane_types[nb]} lane"
        elif not mark_crossable(marks[ego], side):
            out.lane_changes[side], out.lane_change_reasons[side] = False, f"the {side} boundary is {_mark_text(marks[ego])}"
        elif not np.isfinite(geo.distance[nb]) or not _side_is_free(scene, float(geo.nearest[nb, 1]), params, speed):
            out.lane_changes[side], out.lane_change_reasons[side] = False, f"the {side} lane is occupied beside the ego"
        else:
            out.lane_changes[side] = True

    red = _red_lanes(scene)
    # Walk the lane graph ahead up to the first branch: (lane, distance from the ego to the lane's start).
    frontier = [(ego, -float(geo.s_nearest[ego]))]
    seen = {ego}
    path_heading: float | None = None
    while frontier:
        lane, start = frontier.pop(0)
        end = start + float(geo.length[lane])
        if m.lane_is_intersection[lane] and out.intersection_distance_m is None:
            out.intersection_distance_m = max(0.0, start)
        succ = [int(s) for s in m.lane_successors[lane] if _usable_lane(m, int(s))]
        if end > lookahead or not succ:
            if path_heading is None:
                path_heading = float(_wrap(geo.end_heading[lane]))
            continue
        if len(succ) >= 2 and out.branch_distance_m is None:
            out.branch_distance_m = max(0.0, end)
            if out.intersection_distance_m is None and any(m.lane_is_intersection[s] for s in succ):
                out.intersection_distance_m = max(0.0, end)
            classes = set()
            for s in succ:
                if str(m.lane_ids[s]) in red:
                    out.red_light_ahead = True
                else:
                    classes.add(_turn_class(float(_wrap(geo.end_heading[s] - geo.end_heading[lane])), params.turn_angle))
            out.branch_maneuvers = [c for c in ("straight", "left", "right") if c in classes]
            continue
        for s in succ:
            if str(m.lane_ids[s]) in red:
                out.red_light_ahead = True
            if s not in seen:
                seen.add(s)
                frontier.append((s, end))

    branch_phrase = {"straight": "continue straight", "left": "turn left", "right": "turn right"}
    if out.branch_distance_m is not None:
        keep = [branch_phrase[c] for c in out.branch_maneuvers]
    else:
        cls = _turn_class(path_heading or 0.0, params.turn_angle)
        keep = ["continue straight" if cls == "straight" else f"follow the lane {cls}"]
    if out.red_light_ahead:
        keep = ["stop at the red light"] + [k for k in keep if k != "continue straight"]
    changes = [f"change lane {side}" for side in ("left", "right") if out.lane_changes.get(side)]
    out.intents = keep + changes
    alternatives = [k for k in keep if k in ("turn left", "turn right")]
    out.num_maneuvers = int(len(keep) > len(alternatives)) + len(alternatives) + len(changes)
    return out


def _ordinal(k: int) -> str:
    return {1: "first", 2: "second", 3: "third", 4: "fourth", 5: "fifth"}.get(k, f"{k}th")


def _lane_count(m: MapData, geo: _LaneGeometry, ego: int, params: HeuristicParams) -> tuple[int, int]:
    """(number of same-direction lanes, 1-based position of the ego lane from the left) via neighbour links."""
    counts = []
    seen = {ego}
    for side in ("left", "right"):
        k, lane = 0, ego
        while (nxt := neighbor_lane(m, geo, lane, side, params)) >= 0 and nxt not in seen:
            seen.add(nxt)
            k, lane = k + 1, nxt
        counts.append(k)
    return counts[0] + counts[1] + 1, counts[0] + 1


def _mark_text(mark: str) -> str:
    text = str(mark).lower().replace("_", " ")
    return "unmarked" if text in ("", "none") else "of unknown type" if text == "unknown" else f"a {text} line"


def summarize(scene: Scene, a: SceneAnalysis, params: HeuristicParams | None = None) -> str:
    """A short factual SCENE_SUMMARY of what the rules saw (well under 200 words)."""
    params = params or HeuristicParams()
    m = scene.map
    motion = "stationary" if a.speed < 0.5 else f"moving at {a.speed:.1f} m/s"
    parts = []
    if a.ego_lane is None:
        parts.append(f"The ego vehicle is {motion} and is not on a mapped lane in its direction of travel.")
    else:
        n, pos = _lane_count(m, lane_geometry(m), a.ego_lane, params)
        where = "on a single-lane road" if n == 1 else f"in the {_ordinal(pos)} of {n} same-direction lanes (from the left)"
        parts.append(f"The ego vehicle is {motion} {where}.")
        parts.append(
            f"Its left boundary is {_mark_text(m.lane_left_marks[a.ego_lane])} and its right boundary is "
            f"{_mark_text(m.lane_right_marks[a.ego_lane])}."
        )
        if a.intersection_distance_m is not None:
            d = a.intersection_distance_m
            parts.append("The ego vehicle is inside an intersection." if d <= 0.0 else f"An intersection begins {d:.0f} m ahead.")
        if a.branch_distance_m is not None:
            options = ", ".join(a.branch_maneuvers) or "no executable option"
            parts.append(f"The lane splits {a.branch_distance_m:.0f} m ahead ({options}).")
        if a.red_light_ahead:
            parts.append("The traffic light ahead is red.")
        turning = [k for k in a.intents if k.startswith("follow the lane ")]
        if turning:
            parts.append(f"The ego lane turns {turning[0].rsplit(' ', 1)[1]} ahead.")
        for side in ("left", "right"):
            if side in a.lane_changes:
                parts.append(f"The {side} lane is free beside the ego." if a.lane_changes[side] else f"No change to the {side}: {a.lane_change_reasons[side]}.")
    agents = scene.agents
    if len(agents):
        valid = agents.valid[:, AGENT_T0_INDEX]
        near = valid & (np.linalg.norm(agents.poses[:, AGENT_T0_INDEX, :2], axis=1) <= params.nearby_m)
        counts = {t: int(np.sum(near & (agents.types == t))) for t in ("vehicle", "pedestrian", "bicycle")}
        names = {"vehicle": "vehicles", "pedestrian": "pedestrians", "bicycle": "cyclists"}
        listed = [f"{c} {names[t]}" for t, c in counts.items() if c]
        if listed:
            parts.append(f"Within {params.nearby_m:.0f} m there are " + ", ".join(listed) + ".")
        ahead = near & (agents.types == "vehicle") & (agents.poses[:, AGENT_T0_INDEX, 0] > 0) & (np.abs(agents.poses[:, AGENT_T0_INDEX, 1]) < params.lane_half_width_m)
        if np.any(ahead):
            parts.append(f"A vehicle is {float(np.min(agents.poses[ahead, AGENT_T0_INDEX, 0])):.0f} m ahead in the ego lane.")
    else:
        parts.append("No other road users are around.")
    return " ".join(parts)


def heuristic_answer(scene: Scene, params: HeuristicParams | None = None) -> str:
    """The rules' answer to the filter prompt, in its output format."""
    analysis = analyze_scene(scene, params)
    return format_answer(summarize(scene, analysis, params), analysis.intents, analysis.challenging)
