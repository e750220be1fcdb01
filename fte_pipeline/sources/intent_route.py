"""A route per intent: the lane-graph branch that realises left / straight / right within the planning reach.

From the ego's lane (the first lane of the scene's route, else the lane the ego pose matches) the
branches are every successor chain (junction turns) and every chain that first changes into the
left / right same-direction neighbour (lane changes, joined ``LANE_CHANGE_M`` ahead), followed until
``reach`` metres ahead (``ego speed x 4 s + 1/2 x 1.5 m/s^2 x (4 s)^2``: where a 4 s trajectory can
get) and then extended along the straightest successors like the scene's own route. Each branch's
intent is :func:`~fte_pipeline.geometry.intent.geometric_intent` of its centerline pose at the reach.
Per intent the branch without a lane change wins (then the smaller heading change for straight, the
lane id order for ties). The scene's own command keeps the scene's route, so intra-intent scores are
unchanged; an intent no branch realises is infeasible, with the reason.

Everything is in the ego rear-axle frame at t0 (metres, radians).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from fte_pipeline.geometry.intent import GEOMETRIC_INTENTS, geometric_intent
from fte_pipeline.scene.datatypes import EGO_FUTURE_TIMES, Route, Scene
from fte_pipeline.sources.route import (
    CENTERLINE_STEP_M, ROUTE_AHEAD_M, _arc, _extend, _project, _slice, _with_heading, match_lanes,
)

#: acceleration assumed for the reach from a low speed, m/s^2 (PDM-Closed's IDM maximum).
REACH_ACCEL = 1.5
#: a lane change leaves the ego lane this far ahead of the ego's projection and joins the neighbour this much later, m.
LANE_CHANGE_M = (5.0, 15.0)
#: at most this many branches are enumerated per scene.
MAX_BRANCHES = 64
#: a scene-route alias: the intent whose route is the scene's own.
SCENE_ROUTE = "scene"


@dataclass
class IntentRoute:
    """The route of one intent: ``route`` None when infeasible (``reason`` says why); ``lane_change`` True
    when the branch changes lanes; ``own`` True when it is the scene's own route."""

    intent: str
    route: Route | None
    reason: str = ""
    lane_change: bool = False
    own: bool = False


def reach_m(scene: Scene) -> float:
    """Metres a 4 s trajectory can cover from the ego's speed (see the module docstring)."""
    horizon = float(EGO_FUTURE_TIMES[-1])
    speed = float(np.hypot(*scene.ego.velocity))
    return speed * horizon + 0.5 * REACH_ACCEL * horizon**2


def _start_lane(scene: Scene) -> int | None:
    index = scene.map.lane_index()
    for lane_id in scene.route.lane_ids[:1]:
        if str(lane_id) in index:
            return index[str(lane_id)]
    chain, _ = match_lanes(scene.map, np.zeros((1, 3)))
    return chain[0] if chain else None


def _chains(scene: Scene, start: int, reach: float) -> list[tuple[list[int], bool]]:
    """(lane chain, lane change?) of every branch from ``start`` (and its neighbours) up to ``reach`` metres."""
    m = scene.map
    s_ego = _project(m.lane_centerlines[start], np.zeros(2))
    roots: list[tuple[list[int], float, bool]] = [([start], float(_arc(m.lane_centerlines[start])[-1]) - s_ego, False)]
    for nb in (int(m.lane_left_neighbors[start]), int(m.lane_right_neighbors[start])):
        if nb >= 0:
            s_nb = _project(m.lane_centerlines[nb], np.zeros(2))
            roots.append(([start, nb], float(_arc(m.lane_centerlines[nb])[-1]) - s_nb, True))
    out: list[tuple[list[int], bool]] = []
    todo = roots[::-1]
    while todo and len(out) < MAX_BRANCHES:
        chain, length, change = todo.pop()
        succ = [int(s) for s in m.lane_successors[chain[-1]] if int(s) not in chain]
        if length >= reach or not succ:
            out.append((chain, change))
            continue
        for s in sorted(succ, key=lambda s: str(m.lane_ids[s]), reverse=True):
            todo.append((chain + [s], length + float(_arc(m.lane_centerlines[s])[-1]), change))
    return out


def branch_centerline(scene: Scene, chain: list[int], lane_change: bool, step_m: float = CENTERLINE_STEP_M) -> np.ndarray:
    """(C, 3) centerline of a chain from the ego's projection, resampled every ``step_m`` metres; a lane
    change leaves lane 0 ``LANE_CHANGE_M[0]`` ahead and joins lane 1 ``LANE_CHANGE_M[1]`` further on."""
    m = scene.map
    lines = [m.lane_centerlines[i] for i in chain]
    s0 = _project(lines[0], np.zeros(2))
    if lane_change:
        leave = _slice(lines[0], s0, s0 + LANE_CHANGE_M[0])
        s_join = _project(lines[1], leave[-1]) + LANE_CHANGE_M[1] if len(leave) else 0.0
        pieces = [leave, _slice(lines[1], s_join, np.inf)] + lines[2:]
    else:
        pieces = [_slice(lines[0], s0, np.inf)] + lines[1:]
    points = np.concatenate([p for p in pieces if len(p)], axis=0)
    points = points[np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-3])]
    if len(points) < 2:
        return np.zeros((0, 3))
    s = _arc(points)
    t = np.arange(0.0, s[-1], step_m)
    t = np.append(t, s[-1]) if s[-1] - t[-1] > 1e-6 else t
    return _with_heading(np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1))


def lane_change_centerline(scene: Scene, lane: int, neighbour: int) -> np.ndarray:
    """(C, 3) centerline of a change from ``lane`` into its same-direction ``neighbour``, then the
    neighbour's straightest successors up to ``ROUTE_AHEAD_M``."""
    return branch_centerline(scene, _extend(scene.map, [lane, neighbour], ROUTE_AHEAD_M, None), lane_change=True)


def _pose_at(centerline: np.ndarray, s: float) -> np.ndarray:
    arc = _arc(centerline[:, :2])
    heading = np.unwrap(centerline[:, 2])
    return np.array([np.interp(s, arc, centerline[:, 0]), np.interp(s, arc, centerline[:, 1]), np.interp(s, arc, heading)])


def intent_routes(scene: Scene) -> dict[str, IntentRoute]:
    """The route of each of left / straight / right (see the module docstring), keyed by intent."""
    own = scene.ego.command_name
    out: dict[str, IntentRoute] = {}
    if own in GEOMETRIC_INTENTS and len(scene.route.centerline) >= 2:
        out[own] = IntentRoute(own, scene.route, own=True)
    missing = [i for i in GEOMETRIC_INTENTS if i not in out]
    if not missing:
        return out
    m = scene.map
    start = _start_lane(scene) if m.num_lanes else None
    if start is None:
        why = "the map has no lanes" if not m.num_lanes else "the ego pose matches no lane"
        return out | {i: IntentRoute(i, None, why) for i in missing}
    reach = reach_m(scene)
    found: dict[str, list[tuple[tuple, list[int], bool, np.ndarray]]] = {i: [] for i in GEOMETRIC_INTENTS}
    for chain, change in _chains(scene, start, reach):
        full = _extend(m, chain, ROUTE_AHEAD_M, None)
        centerline = branch_centerline(scene, full, change)
        if len(centerline) < 2:
            continue
        end = _pose_at(centerline, reach)
        label = str(geometric_intent(end))
        rank = (change, abs(float(end[2])) if label == "straight" else 0.0, [str(m.lane_ids[i]) for i in full])
        found[label].append((rank, full, change, centerline))
    for intent in missing:
        if not found[intent]:
            counts = ", ".join(f"{k} {len(v)}" for k, v in found.items() if v) or "none"
            out[intent] = IntentRoute(intent, None, f"no lane branch within the {reach:.0f} m reach goes {intent} (branches: {counts})")
            continue
        _, full, change, centerline = min(found[intent], key=lambda f: f[0])
        ids = np.empty(len(full), dtype=object)
        ids[:] = [str(m.lane_ids[i]) for i in full]
        out[intent] = IntentRoute(intent, Route(lane_ids=ids, centerline=centerline, source="map"), lane_change=change)
    return out


def scene_with_route(scene: Scene, intent: IntentRoute) -> Scene:
    """The scene with ``intent``'s route (and a token ``<token>~<intent>`` so per-token caches stay apart);
    the scene itself for its own route."""
    if intent.own or intent.route is None:
        return scene
    return dataclasses.replace(scene, token=f"{scene.token}~{intent.intent}", route=intent.route)


def route_label(intent: IntentRoute | None) -> str:
    """What the scores record as the route: ``scene`` for the scene's own, else the space-joined lane ids."""
    if intent is None or intent.own or intent.route is None:
        return SCENE_ROUTE
    return " ".join(str(x) for x in intent.route.lane_ids)


def scoring_route(scene: Scene, kind: str, intent: str, routes: dict[str, IntentRoute]) -> IntentRoute | None:
    """The intent route a candidate is scored under: an inter-intent ``kind`` of left / straight / right other
    than the scene's command, with a route in ``routes`` (:func:`intent_routes`); None: the scene's own route."""
    ir = routes.get(intent) if kind == "inter" and intent != scene.ego.command_name else None
    return ir if ir is not None and ir.route is not None and not ir.own else None
