"""Route-consistent anchor trajectories of one (scene, intent) from the map, for the search sampler.

Paths: the intent's route centerline shifted by each of ``offsets`` (metres, left positive), optionally
the human GT's own path (:func:`human_path`: the logged driver's line through the lane, as comfortable as
the human by construction; retimed by the speed profiles it yields diverse, smooth samples), and the
adjacent same-direction lanes of the route's first lane (lane changes,
:func:`~fte_pipeline.sources.intent_route.lane_change_centerline`). The ego's own lateral offset from a path
fades out over ``BLEND_S`` seconds (smoothstep), so every anchor starts at the ego.
Speed profiles: PDM-Closed-style targets (``speed_fractions`` x the starting lane's speed limit, the
fallback 15 m/s where the map has none) approached from the ego's speed at +1.5 / -3.0 m/s^2 (PDM-Closed's IDM limits), and
the human's own arc-length profile scaled by each of ``human_scales``. On each path a profile is then
followed behind the objects ahead (IDM interaction term with PDM-Closed's constants: objects on the path
at t0 moving at their along-path t0 speed): ``a = min(a_profile, 1.5 (1 - (s* / gap)^2))``, ``s* = 1 m +
1.5 s v + v dv / (2 sqrt(1.5 x 3))``, at most ``-BRAKE_MAX``; with nothing ahead the profile is kept exactly.
Anchors = paths x profiles,
(A, 8, 3) x, y, heading at 0.5 ... 4.0 s in the ego rear-axle frame at t0, vectorised over anchors.
:func:`pdm_closed_anchors` adds PDM-Closed's own 15 proposals on the intent's route (the scorer's EP reference
set, built from the scene context the scorer caches anyway).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fte_pipeline.geometry.kinematics import peak_lateral_acceleration, steps_from_t0
from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, EGO_FUTURE_TIMES, Route, Scene
from fte_pipeline.scoring.api import pdm_closed_references, scene_context
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.pdm_closed import pdm_closed_proposals
from fte_pipeline.sources.intent_route import lane_change_centerline

DT = 0.1
BLEND_S = 6.0  # s: longer than the 4 s horizon, so an ego off the path drifts back gently (3 s gave anchors twice the human's lateral acceleration)
ACCEL_MAX = 1.5
DECEL_MAX = 3.0
FALLBACK_SPEED_LIMIT = 15.0
BRAKE_MAX = 4.0  # m/s^2, the hardest IDM braking of an anchor
IDM_MIN_GAP = 1.0
IDM_HEADWAY = 1.5
#: rear axle -> front bumper and half width of the ego box, m (NAVSIM's vehicle parameters).
EGO_FRONT = 2.588 + 1.461
EGO_HALF_WIDTH = 1.1485
_FINE = np.round(np.arange(0, EGO_FUTURE_TIMES[-1] + DT / 2, DT), 6)  # 0 .. 4 s
_OUT = np.searchsorted(_FINE, EGO_FUTURE_TIMES - 1e-9)  # indices of 0.5 .. 4.0 s


@dataclass
class Anchors:
    """``poses`` (A, 8, 3) and one ``name`` per anchor ("<path>|<profile>", e.g. "route+0.5|v0.6", "left-lane|h1.2")."""

    poses: np.ndarray
    names: list[str]


def speed_profiles(
    scene: Scene, fractions: list[float], human_scales: list[float], speed_limit: float = float("nan")
) -> tuple[np.ndarray, list[str]]:
    """(P, 41) arc length travelled at 0 .. 4 s every 0.1 s, metres, and the profile names; ``speed_limit``
    m/s (NaN: :data:`FALLBACK_SPEED_LIMIT`)."""
    v0 = float(np.hypot(*scene.ego.velocity))
    limit = speed_limit if np.isfinite(speed_limit) else FALLBACK_SPEED_LIMIT
    targets = np.asarray(fractions, dtype=np.float64) * limit
    v = np.full(len(targets), v0)
    s = np.zeros((len(targets), len(_FINE)))
    for i in range(1, len(_FINE)):
        v = v + np.clip(targets - v, -DECEL_MAX * DT, ACCEL_MAX * DT)
        s[:, i] = s[:, i - 1] + v * DT
    future = np.concatenate([np.zeros((1, 2)), np.asarray(scene.ego.future_poses)[:, :2]])
    human_s = np.interp(_FINE, np.concatenate([[0.0], EGO_FUTURE_TIMES]), np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(future, axis=0), axis=1))]))
    scaled = np.asarray(human_scales, dtype=np.float64)[:, None] * human_s[None]
    names = [f"v{f:g}" for f in fractions] + [f"h{c:g}" for c in human_scales]
    return np.concatenate([s, scaled]), names


def _leads(scene: Scene, path: np.ndarray, arc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Along-path position of the rear (M,) and along-path speed (M,) of the t0 objects on a (C, 3) path, ahead of the ego."""
    ag = scene.agents
    at0 = np.asarray(ag.valid[:, AGENT_T0_INDEX], dtype=bool)
    if not at0.any():
        return np.zeros(0), np.zeros(0)
    centres = ag.poses[at0, AGENT_T0_INDEX, :2]
    d = np.linalg.norm(centres[:, None] - path[None, :, :2], axis=-1)  # (M, C)
    j = np.argmin(d, axis=1)
    dist = d[np.arange(len(j)), j]
    half_len, half_w = ag.sizes[at0, 0] / 2, ag.sizes[at0, 1] / 2
    tangent = np.stack([np.cos(path[j, 2]), np.sin(path[j, 2])], axis=1)
    speed = np.maximum(np.einsum("mc,mc->m", ag.velocities[at0, AGENT_T0_INDEX], tangent), 0.0)
    rear = arc[j] - half_len
    on = (dist <= EGO_HALF_WIDTH + half_w) & (rear > 0.0)
    return rear[on], speed[on]


def _behind_leads(s_free: np.ndarray, rear: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """(P, 41) arc lengths of the free profiles ``s_free`` followed behind leads (IDM interaction term, see the module docstring)."""
    if len(rear) == 0:
        return s_free
    v_free = np.diff(s_free, axis=1) / DT  # (P, 40) speed over each step
    sqrt_ab = np.sqrt(ACCEL_MAX * DECEL_MAX)
    s = np.zeros_like(s_free)
    v = v_free[:, 0].copy()
    for i in range(1, s_free.shape[1]):
        t = _FINE[i - 1]
        ahead = rear[None] + speed[None] * t - s[:, i - 1 : i] - EGO_FRONT  # (P, M)
        k = np.argmin(ahead, axis=1)
        gap = np.maximum(ahead[np.arange(len(k)), k], 0.1)
        dv = v - speed[k]
        s_star = IDM_MIN_GAP + v * IDM_HEADWAY + v * dv / (2 * sqrt_ab)
        a_free = (v_free[:, i - 1] - v) / DT if i > 1 else np.zeros(len(v))
        a = np.maximum(np.minimum(a_free, ACCEL_MAX * (1 - (np.maximum(s_star, 0) / gap) ** 2)), -BRAKE_MAX)
        v = np.maximum(v + a * DT, 0.0)
        s[:, i] = s[:, i - 1] + v * DT
    return s


def _follow(scene: Scene, path: np.ndarray, offset: float, s: np.ndarray, blend_s: float = BLEND_S) -> np.ndarray:
    """(P, 8, 3) poses along a (C, 3) path following the free profiles ``s`` (P, 41) behind the leads, shifted
    ``offset`` m left, blended from the ego."""
    xy = path[:, :2]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    heading = np.unwrap(path[:, 2])
    normal0 = np.array([-np.sin(heading[0]), np.cos(heading[0])])
    d0 = float(-xy[0] @ normal0)  # the ego's lateral offset from the path start
    w = np.clip(_FINE / blend_s, 0.0, 1.0)
    lateral = offset + (d0 - offset) * (1.0 - w * w * (3.0 - 2.0 * w))  # (41,)
    sc = np.clip(_behind_leads(s, *_leads(scene, path, arc)), 0.0, arc[-1])
    h = np.interp(sc, arc, heading)
    px, py = np.interp(sc, arc, xy[:, 0]), np.interp(sc, arc, xy[:, 1])
    x = px - np.sin(h) * lateral[None]
    y = py + np.cos(h) * lateral[None]
    dx, dy = np.gradient(x, DT, axis=1), np.gradient(y, DT, axis=1)
    moving = np.hypot(dx, dy) > 0.2
    yaw = np.where(moving, np.arctan2(dy, dx), h)
    return np.stack([x, y, wrap_angle(yaw)], axis=-1)[:, _OUT]


#: the human path anchor needs the human to travel at least this far in 4 s, m; past its end it goes straight on this far.
HUMAN_PATH_MIN_M = 5.0
HUMAN_PATH_EXTEND_M = 100.0
_HERMITE_STEPS = 10


def human_path(scene: Scene) -> np.ndarray:
    """(C, 3) the human GT's own path from the ego (ego frame): a cubic Hermite curve through t0 and the 8
    poses (tangents along each pose's heading, so the path's direction is continuous), then straight on along
    the last heading for :data:`HUMAN_PATH_EXTEND_M`; (0, 3) when the human travels under
    :data:`HUMAN_PATH_MIN_M` (a standing ego has no path to follow)."""
    pts = np.concatenate([np.zeros((1, 3)), np.asarray(scene.ego.future_poses, dtype=np.float64)])
    pts[:, 2] = np.unwrap(pts[:, 2])
    chord = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
    if chord.sum() < HUMAN_PATH_MIN_M:
        return np.zeros((0, 3))
    u = np.linspace(0.0, 1.0, _HERMITE_STEPS, endpoint=False)[None, :, None]  # (1, S, 1)
    p0, p1 = pts[:-1, None, :2], pts[1:, None, :2]
    tangent = np.stack([np.cos(pts[:, 2]), np.sin(pts[:, 2])], axis=1)  # (9, 2) unit headings
    m0, m1 = chord[:, None, None] * tangent[:-1, None], chord[:, None, None] * tangent[1:, None]
    xy = (2 * u**3 - 3 * u**2 + 1) * p0 + (u**3 - 2 * u**2 + u) * m0 + (-2 * u**3 + 3 * u**2) * p1 + (u**3 - u**2) * m1
    d = (6 * u**2 - 6 * u) * p0 + (3 * u**2 - 4 * u + 1) * m0 + (-6 * u**2 + 6 * u) * p1 + (3 * u**2 - 2 * u) * m1
    heading = np.where(np.linalg.norm(d, axis=2) > 1e-9, np.arctan2(d[..., 1], d[..., 0]), pts[:-1, None, 2])
    end = pts[-1]
    tail = end[None, :2] + HUMAN_PATH_EXTEND_M * tangent[-1:]
    line = np.concatenate([np.concatenate([xy.reshape(-1, 2), heading.reshape(-1, 1)], axis=1),
                           end[None], np.concatenate([tail, [[end[2]]]], axis=1)])
    keep = np.r_[True, np.linalg.norm(np.diff(line[:, :2], axis=0), axis=1) > 1e-6]  # no zero-length segments
    return line[keep]


def build_anchors(
    scene: Scene, route: Route, offsets: list[float], fractions: list[float], human_scales: list[float],
    speed_limit: float = float("nan"), with_human_path: bool = False, blend_s: float = BLEND_S,
) -> Anchors:
    """Anchors of one intent's ``route`` (see the module docstring; ``speed_limit`` m/s, NaN: the fallback),
    and with ``with_human_path`` also along the human's own path (:func:`human_path`, "human|<profile>");
    empty (0, 8, 3) when the route has no centerline."""
    centerline = np.asarray(route.centerline, dtype=np.float64).reshape(-1, 3)
    if len(centerline) < 2:
        return Anchors(np.zeros((0, len(EGO_FUTURE_TIMES), 3)), [])
    paths = [(f"route{o:+g}", centerline, o) for o in offsets]
    if with_human_path:
        line = human_path(scene)
        if len(line) >= 2:
            paths.append(("human", line, 0.0))
    m = scene.map
    index = m.lane_index()
    first = index.get(str(route.lane_ids[0])) if len(route.lane_ids) else None
    if first is not None:
        for side, nb in (("left", m.lane_left_neighbors[first]), ("right", m.lane_right_neighbors[first])):
            if nb >= 0:
                line = lane_change_centerline(scene, first, int(nb))
                if len(line) >= 2:
                    paths.append((f"{side}-lane", line, 0.0))
    s, profile_names = speed_profiles(scene, fractions, human_scales, speed_limit)
    poses = np.concatenate([_follow(scene, p, o, s, blend_s) for _, p, o in paths])
    names = [f"{pn}|{sn}" for pn, _, _ in paths for sn in profile_names]
    return Anchors(poses, names)


def pdm_closed_anchors(scored: Scene, config: ScorerConfig) -> tuple[Anchors, float]:
    """PDM-Closed's 15 proposals on ``scored``'s route (the scene carrying the intent's route) at 0.5 ... 4.0 s,
    named "pdm<offset>|f<fraction>", and that route's starting-lane speed limit (m/s, NaN if unknown)."""
    ctx = scene_context(scored, config)
    poses = pdm_closed_proposals(ctx, config)[:, 5::5]  # (15, 41, 3) at 0.1 s -> 0.5 ... 4.0 s
    names = [f"pdm{o:+g}|f{f:g}" for o in config.pdm_lateral_offsets for f in config.pdm_speed_fractions]
    return Anchors(np.ascontiguousarray(poses), names), float(ctx.speed_limit)


def reference_travel(scored: Scene, config: ScorerConfig) -> float:
    """Distance travelled in 4 s by PDM-Closed's v1.1 EP reference on ``scored``'s route (the proposal the
    PDMS's ego progress is measured against), m."""
    path = pdm_closed_references(scored, config)["v1"]  # cached: the scorer measures EP against the same path
    return float(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1).sum())


#: a perturbation's lateral shift reaches its full size once the trajectory has travelled this far, m.
LATERAL_FULL_AT_M = 20.0
_TAU = np.linspace(0.0, 1.0, len(EGO_FUTURE_TIMES) + 1)  # 0 ... 4 s as fractions of the horizon
#: the lateral shift profile: a quintic "smootherstep" of tau = t / 4 s, zero lateral speed and acceleration at
#: t0 and at 4 s; its peak lateral acceleration is LATERAL_PEAK_ACC x shift / (4 s)^2 (at tau = (3 - sqrt 3) / 6).
LATERAL_RAMP = _TAU**3 * (10.0 - 15.0 * _TAU + 6.0 * _TAU**2)
LATERAL_PEAK_ACC = 10.0 / np.sqrt(3.0)


def _arc(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(N, 9, 2) positions and (N, 9) unwrapped headings at 0 ... 4 s of (N, 8, 3) ego-frame poses (the ego at
    the origin first), their (N, 8) segment lengths and (N, 9) arc lengths, m."""
    xy, heading, seg = steps_from_t0(poses)
    return xy, heading, seg, np.concatenate([np.zeros((len(seg), 1)), np.cumsum(seg, axis=1)], axis=1)


def along_path(poses: np.ndarray, target: np.ndarray, lateral: np.ndarray | None = None) -> np.ndarray:
    """(N, 8, 3) trajectories placed along the paths of (N, 8, 3) ``poses`` (ego frame, 0.5 ... 4.0 s) at the
    arc lengths ``target`` (N, 9), m at 0 ... 4 s (linear past the path's end), optionally shifted ``lateral``
    (N, 9) m to the left of the path; the heading is re-derived from the motion (the path's heading where it
    moves less than 0.2 m/s). Vectorised over N."""
    poses = np.asarray(poses, dtype=np.float64)
    n = len(poses)
    xy, heading, seg, arc = _arc(poses)
    target = np.asarray(target, dtype=np.float64)
    j = np.clip((arc[:, None, :] <= target[:, :, None]).sum(axis=2) - 1, 0, seg.shape[1] - 1)  # (N, 9) segment index
    rows = np.arange(n)[:, None]
    length = seg[rows, j]
    frac = np.where(length > 1e-6, (target - arc[rows, j]) / np.maximum(length, 1e-6), 0.0)  # > 1 extends the last one
    p = xy[rows, j] + frac[..., None] * (xy[rows, j + 1] - xy[rows, j])
    h = heading[rows, j] + np.clip(frac, 0.0, 1.0) * (heading[rows, j + 1] - heading[rows, j])
    if lateral is not None:
        p = p + np.asarray(lateral, dtype=np.float64)[..., None] * np.stack([-np.sin(h), np.cos(h)], axis=-1)
    v = np.gradient(p, 0.5, axis=1)
    yaw = np.where(np.linalg.norm(v, axis=2) > 0.2, np.arctan2(v[..., 1], v[..., 0]), h)
    return np.concatenate([p[:, 1:], wrap_angle(yaw[:, 1:])[..., None]], axis=2)


def arc_lengths(poses: np.ndarray) -> np.ndarray:
    """(N, 9) distance travelled at 0 ... 4 s along (N, 8, 3) ego-frame poses, m."""
    return _arc(np.asarray(poses, dtype=np.float64))[3]


def comfortable_speed_scale(poses: np.ndarray, speed_scale: np.ndarray, lateral_acc: float) -> np.ndarray:
    """(N,) ``speed_scale`` capped so that retiming (N, 8, 3) ``poses`` along their paths keeps their peak lateral
    acceleration (:func:`~fte_pipeline.geometry.kinematics.peak_lateral_acceleration`, which grows with the
    square of the scale) within ``lateral_acc`` m/s^2; a trajectory already above it keeps at most scale 1 (0: no
    cap)."""
    scale = np.asarray(speed_scale, dtype=np.float64)
    if lateral_acc <= 0:
        return scale
    peak = peak_lateral_acceleration(poses)
    cap = np.sqrt(lateral_acc / np.maximum(peak, 1e-9))
    return np.minimum(scale, np.maximum(cap, np.minimum(scale, 1.0)))


def retime(poses: np.ndarray, like: np.ndarray) -> np.ndarray:
    """(N, 8, 3) ``poses`` moved along their own paths so that they travel the distance ``like`` (N, 8, 3)
    travels by every waypoint (:func:`along_path`): the path of one, the speed profile of the other."""
    return along_path(poses, arc_lengths(like))


def perturb(poses: np.ndarray, speed_scale: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """(N, 8, 3) trajectories (ego frame, 0.5 ... 4.0 s) moved to a nearby mode along their own path.

    Each is retimed along its path (the arc length reached at every time x ``speed_scale`` (N,), linearly
    extended past the end) and shifted ``lateral`` (N,) m to the left of its path along :data:`LATERAL_RAMP`
    (0 at t0 with zero lateral speed and acceleration, peak lateral acceleration
    ``LATERAL_PEAK_ACC |lateral| / 16`` m/s^2) and scaled down for short paths (full beyond
    :data:`LATERAL_FULL_AT_M` of travel, so a standing ego is not pushed sideways) (:func:`along_path`).
    """
    poses = np.asarray(poses, dtype=np.float64)
    arc = arc_lengths(poses)
    shift = np.asarray(lateral, dtype=np.float64)[:, None] * np.clip(arc[:, -1:] / LATERAL_FULL_AT_M, 0.0, 1.0) * LATERAL_RAMP[None]
    return along_path(poses, arc * np.asarray(speed_scale, dtype=np.float64)[:, None], shift)
