"""Scene agents -> the PDM scorer's observation on the 0.1 s grid from t0 (NAVSIM metric-cache rules).

NAVSIM builds the observation from the 2 Hz annotation frames: per track, the sightings at t0 + 0.5 j s
(j = 0..10 for v1.1's 5 s, 0..8 for HEAD's 4 s) are linearly interpolated (heading unwrapped) to 0.1 s;
a track is present only within [first, last] sighting, except that a track seen in exactly one frame is
present, unchanged, at every step. We emulate this from the scene's 10 Hz agents by using only their
valid samples at the 2 Hz keyframes. Static classes become static objects (NC 0.5, never "moving").
HEAD's default LogReplay traffic policy additionally drops every track whose t0 box intersects the t0
ego box.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba
import numpy as np

from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, AGENT_TYPES, Scene
from fte_pipeline.scoring import ego_geometry
from fte_pipeline.scoring.metrics.geometry import _separated_on_axes
from fte_pipeline.scoring.simulation import _wrap

KEYFRAME_STRIDE = 5
STEPS_V1 = 51  # t = 0.0 .. 5.0 s
STEPS_V2 = 41  # t = 0.0 .. 4.0 s
_AGENT_SET = frozenset(AGENT_TYPES)
_LOG_REPLAY_MARGIN = 1.0  # m: LogReplay skips the SAT test for boxes whose circumcircle is farther from the ego's


@dataclass
class Observation:
    """Object boxes per 0.1 s step from t0 (step s = t0 + 0.1 s * s), ego t0 frame.

    Attributes:
        ids: (N,) track ids.
        corners: (N, S, 4, 2) FL, RL, RR, FR box corners (NaN where absent).
        centroids: (N, S, 2) box centres.
        present: (N, S) bool.
        radius: (N,) half-diagonal of each box, m.
        is_agent: (N,) bool, vehicle / pedestrian / bicycle (else a static object).
        speed: (N,) speed of the first-occurrence record (0 for static objects), m/s.
        velocity: (N, 2) vx, vy of the first-occurrence record (0 for static objects), m/s.
        bounds_lo / bounds_hi: (N, 2) bounding box of each object's boxes over all steps (prefilter), m.
    """

    ids: np.ndarray
    corners: np.ndarray
    centroids: np.ndarray
    present: np.ndarray
    radius: np.ndarray
    is_agent: np.ndarray
    speed: np.ndarray
    velocity: np.ndarray
    bounds_lo: np.ndarray
    bounds_hi: np.ndarray

    @property
    def num_steps(self) -> int:
        return self.present.shape[1]

    def select(self, keep: np.ndarray) -> "Observation":
        return Observation(*(getattr(self, f)[keep] for f in self.__dataclass_fields__))


@numba.njit(cache=True)
def _interpolate_tracks(poses, valid, sizes, velocities, is_agent, num_steps, ego_box):
    """The observation's tracks from the scene's (N, 66) agent arrays (see the module docstring): the tracks
    sighted (valid, finite pose) in a 2 Hz keyframe of the ``num_steps`` steps, less those whose t0 box meets
    the ego box ``ego_box`` (5, 2) FL, RL, RR, FR, CENTER (no such test when it has no rows).

    Returns the kept tracks' agent indices (M,), corners (M, S, 4, 2) and centres (M, S, 2) (NaN where absent),
    present (M, S), the (M, 2) bounds of each track's boxes, half lengths / widths (M,) and the first sighting's
    velocity (M, 2) (0 for static objects).
    """
    n = poses.shape[0]
    nf = (num_steps - 1) // KEYFRAME_STRIDE + 1
    sighted = np.zeros((n, nf), dtype=np.bool_)
    seen = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        for f in range(nf):
            j = AGENT_T0_INDEX + KEYFRAME_STRIDE * f
            sighted[i, f] = valid[i, j] and np.isfinite(poses[i, j, 0]) and np.isfinite(poses[i, j, 1]) \
                and np.isfinite(poses[i, j, 2])
            if sighted[i, f] and (m == 0 or seen[m - 1] != i):
                seen[m] = i
                m += 1
    half_l, half_w = np.empty(m), np.empty(m)
    for k in range(m):
        half_l[k], half_w[k] = np.abs(sizes[seen[k], 0]) / 2, np.abs(sizes[seen[k], 1]) / 2
    corners = np.full((m, num_steps, 4, 2), np.nan)
    centres = np.full((m, num_steps, 2), np.nan)
    present = np.zeros((m, num_steps), dtype=np.bool_)
    lo = np.full((m, 2), np.inf)
    hi = np.full((m, 2), -np.inf)
    velocity = np.zeros((m, 2))
    radius = np.hypot(half_l, half_w)
    for k in range(m):
        i = seen[k]
        count, first = 0, -1
        for f in range(nf):
            if sighted[i, f]:
                count += 1
                first = f if first < 0 else first
        if is_agent[i]:
            j = AGENT_T0_INDEX + KEYFRAME_STRIDE * first
            velocity[k, 0], velocity[k, 1] = velocities[i, j, 0], velocities[i, j, 1]
        h_prev, c, sn = np.nan, 1.0, 0.0
        a_prev, b_prev, dh = -1, -1, 0.0
        for s in range(num_steps):
            if count == 1:  # seen in exactly one keyframe: that box at every step
                a, b, w = first, first, 0.0
            else:
                a = s // KEYFRAME_STRIDE
                while a >= 0 and not sighted[i, a]:
                    a -= 1
                b = (s + KEYFRAME_STRIDE - 1) // KEYFRAME_STRIDE
                while b < nf and not sighted[i, b]:
                    b += 1
                if a < 0 or b >= nf:
                    continue
                w = (s - KEYFRAME_STRIDE * a) / (KEYFRAME_STRIDE * (b - a)) if b > a else 0.0
            ja, jb = AGENT_T0_INDEX + KEYFRAME_STRIDE * a, AGENT_T0_INDEX + KEYFRAME_STRIDE * b
            if a != a_prev or b != b_prev:  # the heading change of a keyframe pair, once per pair
                dh = _wrap(poses[i, jb, 2] - poses[i, ja, 2])
                a_prev, b_prev = a, b
            x = poses[i, ja, 0] + w * (poses[i, jb, 0] - poses[i, ja, 0])
            y = poses[i, ja, 1] + w * (poses[i, jb, 1] - poses[i, ja, 1])
            h = _wrap(poses[i, ja, 2] + w * dh)
            present[k, s] = True
            centres[k, s, 0], centres[k, s, 1] = x, y
            if h != h_prev:  # static objects keep their heading: reuse its cos / sin
                c, sn, h_prev = np.cos(h), np.sin(h), h
            fx, fy, lx, ly = c * half_l[k], sn * half_l[k], -sn * half_w[k], c * half_w[k]
            corners[k, s, 0, 0], corners[k, s, 0, 1] = x + fx + lx, y + fy + ly
            corners[k, s, 1, 0], corners[k, s, 1, 1] = x - fx + lx, y - fy + ly
            corners[k, s, 2, 0], corners[k, s, 2, 1] = x - fx - lx, y - fy - ly
            corners[k, s, 3, 0], corners[k, s, 3, 1] = x + fx - lx, y + fy - ly
            lo[k, 0], lo[k, 1] = min(lo[k, 0], x - radius[k]), min(lo[k, 1], y - radius[k])
            hi[k, 0], hi[k, 1] = max(hi[k, 0], x + radius[k]), max(hi[k, 1], y + radius[k])
    if ego_box.shape[0] == 0:
        return seen[:m], corners, centres, present, lo, hi, half_l, half_w, velocity
    keep = np.ones(m, dtype=np.bool_)
    cx, cy = ego_box[ego_geometry.CENTER, 0], ego_box[ego_geometry.CENTER, 1]
    for k in range(m):
        # exact SAT only for boxes whose circumcircle comes within the margin of the ego's (others cannot touch)
        if present[k, 0] and np.hypot(centres[k, 0, 0] - cx, centres[k, 0, 1] - cy) - radius[k] \
                <= ego_geometry.CIRCUMRADIUS + _LOG_REPLAY_MARGIN:
            keep[k] = not _boxes_intersect(ego_box[:4], corners[k, 0])
    if keep.all():
        return seen[:m], corners, centres, present, lo, hi, half_l, half_w, velocity
    kept = np.flatnonzero(keep)
    return (seen[kept], corners[kept], centres[kept], present[kept], lo[kept], hi[kept], half_l[kept], half_w[kept],
            velocity[kept])


@numba.njit(cache=True)
def _boxes_intersect(a, b) -> bool:
    """``metrics.geometry.convex_intersects`` of two (4, 2) boxes (closed sets): SAT on all 4 + 4 edges."""
    return not (_separated_on_axes(a, 4, b, 4, a, 4) or _separated_on_axes(a, 4, b, 4, b, 4))


_NO_BOX = np.zeros((0, 2))
_NO_BOX.flags.writeable = False  # read-only like the ego box: one specialisation of the kernel


@functools.cache
def _ego_box() -> np.ndarray:
    """(5, 2) FL, RL, RR, FR, CENTER of the t0 ego box (read-only)."""
    box = ego_geometry.ego_coords(np.zeros(3))
    box.flags.writeable = False
    return box


def build_observation(scene: Scene, num_steps: int, log_replay: bool) -> Observation:
    """The observation over ``num_steps`` 0.1 s steps from t0 (51: v1.1, 41: HEAD with ``log_replay``)."""
    agents = scene.agents
    is_agent = np.array([t in _AGENT_SET for t in agents.types], dtype=bool)
    keep, corners, centres, present, lo, hi, half_l, half_w, velocity = _interpolate_tracks(
        np.ascontiguousarray(agents.poses, dtype=np.float64), np.ascontiguousarray(agents.valid, dtype=bool),
        np.ascontiguousarray(agents.sizes, dtype=np.float64), np.ascontiguousarray(agents.velocities, dtype=np.float64),
        is_agent, num_steps, _ego_box() if log_replay else _NO_BOX)
    return Observation(
        ids=np.asarray(agents.ids)[keep],
        corners=corners,
        centroids=centres,
        present=present,
        radius=np.hypot(half_l, half_w),
        is_agent=is_agent[keep],
        speed=np.hypot(velocity[:, 0], velocity[:, 1]),
        velocity=velocity,
        bounds_lo=lo,
        bounds_hi=hi,
    )



#: PDM-Closed forecast (NAVSIM ``PDMObjectManager``): nearest objects kept per class, static objects 50.
FORECAST_MAX_OBJECTS = {"vehicle": 50, "pedestrian": 25, "bicycle": 10}
FORECAST_MAX_STATIC = 50
FORECAST_RADIUS = 100.0  # m, from the ego centre (PDM-Closed map_radius)
FORECAST_RESOLUTION = 2  # steps: the forecast is sampled every 0.2 s and held for two 0.1 s steps


_FORECAST_CLASS = {name: g for g, name in enumerate(FORECAST_MAX_OBJECTS, 1)}  # 0: static objects
_FORECAST_MOST = (FORECAST_MAX_STATIC, *FORECAST_MAX_OBJECTS.values())


@numba.njit(cache=True)
def _forecast_boxes(pose, speed, cos_t, sin_t, c, sn, half_l, half_w, radius, num_steps, ego_box):
    """The forecast's boxes (N, S, 4, 2) FL, RL, RR, FR and centres (N, S, 2): t0 pose (N, 3) moved by speed (N,)
    along the track heading (cos_t, sin_t (N,)) for t = (s // FORECAST_RESOLUTION) * FORECAST_RESOLUTION * 0.1 s,
    box heading kept (c, sn (N,)); the (N, 2) bounds of the centres -+ ``radius`` (the centres move
    monotonically in t, so their extremes are at the first and last step); and (N,) whether the t0 box meets
    the t0 ego box ``ego_box`` (5, 2)."""
    n = pose.shape[0]
    corners = np.empty((n, num_steps, 4, 2))
    centres = np.empty((n, num_steps, 2))
    lo = np.empty((n, 2))
    hi = np.empty((n, 2))
    hit = np.zeros(n, dtype=np.bool_)
    box = np.empty((4, 2))
    cx, cy = ego_box[ego_geometry.CENTER, 0], ego_box[ego_geometry.CENTER, 1]
    for i in range(n):
        dx, dy = speed[i] * cos_t[i], speed[i] * sin_t[i]
        fx, fy, lx, ly = c[i] * half_l[i], sn[i] * half_l[i], -sn[i] * half_w[i], c[i] * half_w[i]
        box[0, 0], box[0, 1] = fx + lx, fy + ly
        box[1, 0], box[1, 1] = -fx + lx, -fy + ly
        box[2, 0], box[2, 1] = -fx - lx, -fy - ly
        box[3, 0], box[3, 1] = fx - lx, fy - ly
        for s in range(num_steps):
            t = ((s // FORECAST_RESOLUTION) * FORECAST_RESOLUTION) * 0.1
            x, y = pose[i, 0] + t * dx, pose[i, 1] + t * dy
            centres[i, s, 0], centres[i, s, 1] = x, y
            for k in range(4):
                corners[i, s, k, 0], corners[i, s, k, 1] = x + box[k, 0], y + box[k, 1]
        for d in range(2):
            a, b = centres[i, 0, d], centres[i, num_steps - 1, d]
            nan = a != a or b != b  # np.minimum / np.maximum propagate NaN
            lo[i, d] = (np.nan if nan else min(a, b)) - radius[i]
            hi[i, d] = (np.nan if nan else max(a, b)) + radius[i]
        # exact SAT only for boxes whose circumcircle comes within the margin of the ego's (others cannot touch)
        if np.hypot(centres[i, 0, 0] - cx, centres[i, 0, 1] - cy) - radius[i] \
                <= ego_geometry.CIRCUMRADIUS + _LOG_REPLAY_MARGIN:
            hit[i] = _boxes_intersect(ego_box[:4], corners[i, 0])
    return corners, centres, lo, hi, hit


def build_forecast(scene: Scene, num_steps: int = STEPS_V1) -> tuple[Observation, np.ndarray]:
    """PDM-Closed's own observation: the t0 boxes moved at constant velocity, and their (N,) t0 headings.

    NAVSIM ``PDMObservation.update``: objects within 100 m of the ego centre, the nearest 50 vehicles,
    25 pedestrians, 10 bicycles and 50 static objects (static first, then by class, each by distance);
    an agent moves at |v| along its box heading (reversed when it drives backwards), static objects stay;
    step s shows the forecast at (s // 2) * 0.2 s; objects whose t0 box touches the t0 ego box are
    dropped (NAVSIM's ``collided_track_ids``, ignored by its scorer and lead-agent search alike).
    """
    agents = scene.agents
    pose = np.asarray(agents.poses[:, AGENT_T0_INDEX], dtype=np.float64).reshape(-1, 3)
    group = np.array([_FORECAST_CLASS.get(t, 0) for t in agents.types], dtype=np.int64)
    ok = np.asarray(agents.valid[:, AGENT_T0_INDEX], dtype=bool) & np.isfinite(pose).all(axis=1)
    dist = np.hypot(pose[:, 0] - ego_geometry.REAR_AXLE_TO_CENTER, pose[:, 1])
    ok &= dist <= FORECAST_RADIUS
    keep = []
    for g, most in enumerate(_FORECAST_MOST):
        idx = np.flatnonzero(ok & (group == g))
        keep.append(idx[np.argsort(dist[idx])][:most] if len(idx) > 1 else idx)
    keep = np.concatenate(keep)
    pose, is_agent = pose[keep], group[keep] > 0
    vel = np.asarray(agents.velocities[keep, AGENT_T0_INDEX], dtype=np.float64).reshape(-1, 2)
    vel[~is_agent] = 0.0
    speed = np.hypot(vel[:, 0], vel[:, 1])
    heading = pose[:, 2]
    # trigonometry and hypot in numpy (its vectorised functions may differ from libm in the last bit)
    course = heading - np.arctan2(vel[:, 1], vel[:, 0])
    track_heading = np.where(np.abs(np.arctan2(np.sin(course), np.cos(course))) < np.pi / 2, heading, heading + np.pi)
    half_l = np.abs(agents.sizes[keep, 0]) / 2
    half_w = np.abs(agents.sizes[keep, 1]) / 2
    radius = np.hypot(half_l, half_w)
    corners, centres, lo, hi, hit = _forecast_boxes(pose, speed, np.cos(track_heading), np.sin(track_heading),
                                                    np.cos(heading), np.sin(heading), half_l, half_w, radius,
                                                    num_steps, _ego_box())
    obs = Observation(
        ids=np.asarray(agents.ids)[keep], corners=corners, centroids=centres,
        present=np.ones(centres.shape[:2], dtype=bool), radius=radius, is_agent=is_agent, speed=speed,
        velocity=vel, bounds_lo=lo, bounds_hi=hi,
    )
    if not hit.any():  # nothing collided (the usual case): no copy
        return obs, heading.copy()
    return obs.select(~hit), heading[~hit]
