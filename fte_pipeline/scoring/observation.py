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

from dataclasses import dataclass

import numba
import numpy as np

from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, AGENT_TYPES, Scene
from fte_pipeline.scoring import ego_geometry
from fte_pipeline.scoring.metrics.geometry import convex_intersects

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
def _interpolate_tracks(poses, sighted, num_steps, half_l, half_w):
    """Per track, boxes on the 0.1 s grid from its 2 Hz keyframe sightings (see the module docstring).

    poses (N, F, 3) keyframe box centres / headings, sighted (N, F); returns corners (N, S, 4, 2) and
    centres (N, S, 2) (NaN where absent), present (N, S) and the (N, 2) bounds of each track's boxes.
    """
    n, nf = sighted.shape
    corners = np.full((n, num_steps, 4, 2), np.nan)
    centres = np.full((n, num_steps, 2), np.nan)
    present = np.zeros((n, num_steps), dtype=np.bool_)
    lo = np.full((n, 2), np.inf)
    hi = np.full((n, 2), -np.inf)
    radius = np.hypot(half_l, half_w)
    for i in range(n):
        count = 0
        for f in range(nf):
            count += sighted[i, f]
        h_prev, c, sn = np.nan, 1.0, 0.0
        for s in range(num_steps):
            f_lo, f_hi = s // KEYFRAME_STRIDE, (s + KEYFRAME_STRIDE - 1) // KEYFRAME_STRIDE
            if count == 1:  # seen in exactly one keyframe: that box at every step
                a = 0
                while not sighted[i, a]:
                    a += 1
                b = a
                w = 0.0
            else:
                a = f_lo
                while a >= 0 and not sighted[i, a]:
                    a -= 1
                b = f_hi
                while b < nf and not sighted[i, b]:
                    b += 1
                if a < 0 or b >= nf:
                    continue
                w = (s - KEYFRAME_STRIDE * a) / (KEYFRAME_STRIDE * (b - a)) if b > a else 0.0
            x = poses[i, a, 0] + w * (poses[i, b, 0] - poses[i, a, 0])
            y = poses[i, a, 1] + w * (poses[i, b, 1] - poses[i, a, 1])
            dh = ((poses[i, b, 2] - poses[i, a, 2]) + np.pi) % (2.0 * np.pi) - np.pi
            h = ((poses[i, a, 2] + w * dh) + np.pi) % (2.0 * np.pi) - np.pi
            present[i, s] = True
            centres[i, s, 0], centres[i, s, 1] = x, y
            if h != h_prev:  # static objects keep their heading: reuse its cos / sin
                c, sn, h_prev = np.cos(h), np.sin(h), h
            fx, fy, lx, ly = c * half_l[i], sn * half_l[i], -sn * half_w[i], c * half_w[i]
            corners[i, s, 0, 0], corners[i, s, 0, 1] = x + fx + lx, y + fy + ly
            corners[i, s, 1, 0], corners[i, s, 1, 1] = x - fx + lx, y - fy + ly
            corners[i, s, 2, 0], corners[i, s, 2, 1] = x - fx - lx, y - fy - ly
            corners[i, s, 3, 0], corners[i, s, 3, 1] = x + fx - lx, y + fy - ly
            lo[i, 0], lo[i, 1] = min(lo[i, 0], x - radius[i]), min(lo[i, 1], y - radius[i])
            hi[i, 0], hi[i, 1] = max(hi[i, 0], x + radius[i]), max(hi[i, 1], y + radius[i])
    return corners, centres, present, lo, hi


def build_observation(scene: Scene, num_steps: int, log_replay: bool) -> Observation:
    """The observation over ``num_steps`` 0.1 s steps from t0 (51: v1.1, 41: HEAD with ``log_replay``)."""
    agents = scene.agents
    frames = AGENT_T0_INDEX + KEYFRAME_STRIDE * np.arange((num_steps - 1) // KEYFRAME_STRIDE + 1)
    poses = agents.poses[:, frames].reshape(len(agents), len(frames), 3)
    sighted = agents.valid[:, frames].reshape(poses.shape[:2]) & np.isfinite(poses).all(axis=2)
    seen = np.flatnonzero(sighted.any(axis=1))
    poses, sighted = np.ascontiguousarray(poses[seen]), np.ascontiguousarray(sighted[seen])
    half_l = np.abs(agents.sizes[seen, 0]) / 2
    half_w = np.abs(agents.sizes[seen, 1]) / 2
    corners, centres, present, lo, hi = _interpolate_tracks(poses, sighted, num_steps, half_l, half_w)
    is_agent = np.array([str(t) in _AGENT_SET for t in agents.types[seen]], dtype=bool)
    first = np.argmax(sighted, axis=1)
    velocity = agents.velocities[seen, frames[first], :2].reshape(len(seen), 2)
    velocity = np.where(is_agent[:, None], velocity, 0.0)
    obs = Observation(
        ids=np.asarray(agents.ids)[seen],
        corners=corners,
        centroids=centres,
        present=present,
        radius=np.hypot(half_l, half_w),
        is_agent=is_agent,
        speed=np.hypot(velocity[:, 0], velocity[:, 1]),
        velocity=velocity,
        bounds_lo=lo,
        bounds_hi=hi,
    )
    if log_replay and len(obs.ids):
        ego0 = ego_geometry.ego_coords(np.zeros(3))
        # exact SAT only for boxes whose circumcircle comes within the margin of the ego's (others cannot touch)
        gap = np.hypot(*(centres[:, 0] - ego0[ego_geometry.CENTER]).T) - obs.radius
        idx = np.flatnonzero(present[:, 0] & (gap <= ego_geometry.CIRCUMRADIUS + _LOG_REPLAY_MARGIN))
        if len(idx):
            hit = np.zeros(len(obs.ids), dtype=bool)
            hit[idx] = convex_intersects(np.broadcast_to(ego0[:4], (len(idx), 4, 2)), obs.corners[idx, 0])
            obs = obs.select(~hit) if hit.any() else obs
    return obs


#: PDM-Closed forecast (NAVSIM ``PDMObjectManager``): nearest objects kept per class, static objects 50.
FORECAST_MAX_OBJECTS = {"vehicle": 50, "pedestrian": 25, "bicycle": 10}
FORECAST_MAX_STATIC = 50
FORECAST_RADIUS = 100.0  # m, from the ego centre (PDM-Closed map_radius)
FORECAST_RESOLUTION = 2  # steps: the forecast is sampled every 0.2 s and held for two 0.1 s steps


@numba.njit(cache=True)
def _forecast_boxes(pose, speed, cos_t, sin_t, c, sn, half_l, half_w, radius, num_steps):
    """The forecast's boxes (N, S, 4, 2) FL, RL, RR, FR and centres (N, S, 2): t0 pose (N, 3) moved by speed (N,)
    along the track heading (cos_t, sin_t (N,)) for t = (s // FORECAST_RESOLUTION) * FORECAST_RESOLUTION * 0.1 s,
    box heading kept (c, sn (N,)); and the (N, 2) bounds of the centres -+ ``radius`` (the centres move
    monotonically in t, so their extremes are at the first and last step)."""
    n = pose.shape[0]
    corners = np.empty((n, num_steps, 4, 2))
    centres = np.empty((n, num_steps, 2))
    lo = np.empty((n, 2))
    hi = np.empty((n, 2))
    box = np.empty((4, 2))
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
    return corners, centres, lo, hi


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
    vel = np.asarray(agents.velocities[:, AGENT_T0_INDEX], dtype=np.float64).reshape(-1, 2)
    types = np.asarray(agents.types).astype(str)
    ok = np.asarray(agents.valid[:, AGENT_T0_INDEX], dtype=bool) & np.isfinite(pose).all(axis=1)
    ego_centre = np.array([ego_geometry.REAR_AXLE_TO_CENTER, 0.0])
    dist = np.hypot(pose[:, 0] - ego_centre[0], pose[:, 1] - ego_centre[1])
    ok &= dist <= FORECAST_RADIUS
    is_agent = np.isin(types, AGENT_TYPES)
    groups = [np.flatnonzero(ok & ~is_agent)[np.argsort(dist[ok & ~is_agent])][:FORECAST_MAX_STATIC]]
    for name, most in FORECAST_MAX_OBJECTS.items():
        idx = np.flatnonzero(ok & (types == name))
        groups.append(idx[np.argsort(dist[idx])][:most])
    keep = np.concatenate(groups).astype(np.int64)
    pose, vel, is_agent = pose[keep], np.where(is_agent[keep, None], vel[keep], 0.0), is_agent[keep]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    forward = np.abs(np.arctan2(np.sin(pose[:, 2] - np.arctan2(vel[:, 1], vel[:, 0])),
                                np.cos(pose[:, 2] - np.arctan2(vel[:, 1], vel[:, 0])))) < np.pi / 2
    track_heading = np.where(forward, pose[:, 2], pose[:, 2] + np.pi)
    # trigonometry and hypot in numpy (its vectorised functions may differ from libm in the last bit)
    cos_t, sin_t = np.cos(track_heading), np.sin(track_heading)
    half_l = np.abs(agents.sizes[keep, 0]) / 2
    half_w = np.abs(agents.sizes[keep, 1]) / 2
    radius = np.hypot(half_l, half_w)
    corners, centres, lo, hi = _forecast_boxes(np.ascontiguousarray(pose), speed, cos_t, sin_t, np.cos(pose[:, 2]),
                                               np.sin(pose[:, 2]), half_l, half_w, radius, num_steps)
    obs = Observation(
        ids=np.asarray(agents.ids)[keep], corners=corners, centroids=centres,
        present=np.ones(centres.shape[:2], dtype=bool), radius=radius, is_agent=is_agent, speed=speed,
        velocity=vel, bounds_lo=lo, bounds_hi=hi,
    )
    hit = np.zeros(len(keep), dtype=bool)
    if len(keep):
        ego0 = ego_geometry.ego_coords(np.zeros(3))
        # exact SAT only for boxes whose circumcircle comes within the margin of the ego's (others cannot touch)
        gap = np.hypot(*(centres[:, 0] - ego0[ego_geometry.CENTER]).T) - radius
        idx = np.flatnonzero(gap <= ego_geometry.CIRCUMRADIUS + _LOG_REPLAY_MARGIN)
        if len(idx):
            hit[idx] = convex_intersects(np.broadcast_to(ego0[:4], (len(idx), 4, 2)), corners[idx, 0])
    if not hit.any():  # nothing collided (the usual case): no copy
        return obs, pose[:, 2].copy()
    return obs.select(~hit), pose[~hit, 2]
