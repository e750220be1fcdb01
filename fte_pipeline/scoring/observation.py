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

import numpy as np

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, AGENT_TYPES, Scene
from fte_pipeline.scoring import ego_geometry
from fte_pipeline.scoring.metrics.geometry import convex_intersects

KEYFRAME_STRIDE = 5
STEPS_V1 = 51  # t = 0.0 .. 5.0 s
STEPS_V2 = 41  # t = 0.0 .. 4.0 s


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


def build_observation(scene: Scene, num_steps: int, log_replay: bool) -> Observation:
    """The observation over ``num_steps`` 0.1 s steps from t0 (51: v1.1, 41: HEAD with ``log_replay``)."""
    agents = scene.agents
    n = len(agents)
    last_frame = (num_steps - 1) // KEYFRAME_STRIDE
    frames = AGENT_T0_INDEX + KEYFRAME_STRIDE * np.arange(last_frame + 1)
    nf = len(frames)
    poses = agents.poses[:, frames] if n else np.zeros((0, nf, 3))
    sighted = (agents.valid[:, frames] if n else np.zeros((0, nf), bool)) & np.isfinite(poses).all(axis=2)
    count = sighted.sum(axis=1)
    seen_any = count > 0
    fidx = np.arange(nf)
    prev = np.maximum.accumulate(np.where(sighted, fidx, -1), axis=1)  # last sighting <= frame
    nxt = np.minimum.accumulate(np.where(sighted, fidx, nf)[:, ::-1], axis=1)[:, ::-1]  # first sighting >= frame
    steps = np.arange(num_steps)
    lo = prev[:, steps // KEYFRAME_STRIDE]  # (N, S)
    hi = nxt[:, (steps + KEYFRAME_STRIDE - 1) // KEYFRAME_STRIDE]
    present = (lo >= 0) & (hi < nf)
    lo_c, hi_c = np.clip(lo, 0, nf - 1), np.clip(hi, 0, nf - 1)
    span = KEYFRAME_STRIDE * (hi_c - lo_c)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(span > 0, (steps[None, :] - KEYFRAME_STRIDE * lo_c) / np.maximum(span, 1), 0.0)
    rows = np.arange(n)[:, None]
    p_lo, p_hi = poses[rows, lo_c], poses[rows, hi_c]  # (N, S, 3)
    x = p_lo[..., 0] + w * (p_hi[..., 0] - p_lo[..., 0])
    y = p_lo[..., 1] + w * (p_hi[..., 1] - p_lo[..., 1])
    h = wrap_angle(p_lo[..., 2] + w * wrap_angle(p_hi[..., 2] - p_lo[..., 2]))
    single = count == 1  # seen in exactly one keyframe: that box at every step
    if single.any():
        only = np.argmax(sighted[single], axis=1)
        p1 = poses[np.flatnonzero(single), only]
        x[single], y[single], h[single] = p1[:, 0:1], p1[:, 1:2], p1[:, 2:3]
        present[single] = True
    x, y, h = (np.where(present, a, np.nan) for a in (x, y, h))
    first = np.argmax(sighted, axis=1) if n else np.zeros(0, np.int64)
    velocity = agents.velocities[np.arange(n), frames[first], :2] if n else np.zeros((0, 2))
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    is_agent = np.isin(agents.types.astype(str), AGENT_TYPES) if n else np.zeros(0, bool)
    speed = np.where(is_agent, speed, 0.0)
    velocity = np.where(is_agent[:, None], velocity, 0.0)
    half_l = np.abs(agents.sizes[:, 0]) / 2 if n else np.zeros(0)
    half_w = np.abs(agents.sizes[:, 1]) / 2 if n else np.zeros(0)
    corners = ego_geometry.box_corners(x, y, h, half_l[:, None], half_w[:, None])
    centres, radius = np.stack([x, y], axis=-1), np.hypot(half_l, half_w)
    obs = Observation(
        ids=np.asarray(agents.ids),
        corners=corners,
        centroids=centres,
        present=present,
        radius=radius,
        is_agent=is_agent,
        speed=speed,
        velocity=velocity,
        bounds_lo=np.where(present[..., None], centres, np.inf).min(axis=1) - radius[:, None],
        bounds_hi=np.where(present[..., None], centres, -np.inf).max(axis=1) + radius[:, None],
    ).select(seen_any)
    if log_replay and len(obs.ids):
        ego0 = ego_geometry.ego_coords(np.zeros(3))[:4]
        at_t0 = obs.present[:, 0]
        hit = np.zeros(len(obs.ids), dtype=bool)
        idx = np.flatnonzero(at_t0)
        hit[idx] = convex_intersects(np.broadcast_to(ego0, (len(idx), 4, 2)), obs.corners[idx, 0])
        obs = obs.select(~hit)
    return obs
