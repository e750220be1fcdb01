"""Object-based sub-metrics: NC (at-fault collisions), TTC, TLC (red lights), vectorised over proposals.

NAVSIM loops over time with per-proposal ignore lists. A contact with an object is only ever judged at
the *first* step (NC) or first (step, projection) in loop order (TTC) at which it is not skipped: a
non-at-fault / non-violating first contact puts the object on the ignore list, an at-fault one already
sets the minimum. So we find the first event per (proposal, object) and classify only those.
"""

from __future__ import annotations

import numpy as np

from fte_pipeline.scoring import ego_geometry
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import RedLights
from fte_pipeline.scoring.metrics.area import EgoAreas
from fte_pipeline.scoring.metrics.geometry import convex_intersects, polygon_intersects_boxes
from fte_pipeline.scoring.observation import Observation
from fte_pipeline.scoring.simulation import HEADING, VX, VY

FL, FR, CENTER = ego_geometry.FRONT_LEFT, ego_geometry.FRONT_RIGHT, ego_geometry.CENTER


def _angle_deg(states: np.ndarray, centroid: np.ndarray) -> np.ndarray:
    """(P,) angle between the ego heading and the rear axle -> centroid vector, degrees."""
    v = centroid - states[:, :2]
    norm = np.hypot(v[:, 0], v[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (np.cos(states[:, HEADING]) * v[:, 0] + np.sin(states[:, HEADING]) * v[:, 1]) / norm
    return np.degrees(np.arccos(np.clip(np.nan_to_num(cos, nan=1.0), -1.0, 1.0)))


def _candidate_pairs(centers: np.ndarray, obs: Observation, steps: int, margin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, n) pairs whose swept bounding boxes over ``steps`` come within reach; centers (K, T, 2)."""
    reach = ego_geometry.CIRCUMRADIUS + margin[:, None]  # (K, 1)
    elo = centers.min(axis=1) - reach
    ehi = centers.max(axis=1) + reach
    c = obs.centroids[:, :steps]
    pres = obs.present[:, :steps]
    alo = np.where(pres[..., None], c, np.inf).min(axis=1) - obs.radius[:, None]
    ahi = np.where(pres[..., None], c, -np.inf).max(axis=1) + obs.radius[:, None]
    ok = pres.any(axis=1)
    hit = (
        (elo[:, None, 0] <= ahi[None, :, 0]) & (ehi[:, None, 0] >= alo[None, :, 0])
        & (elo[:, None, 1] <= ahi[None, :, 1]) & (ehi[:, None, 1] >= alo[None, :, 1]) & ok[None, :]
    )
    return np.nonzero(hit)


def no_at_fault_collisions(
    states: np.ndarray, coords: np.ndarray, areas: EgoAreas, obs: Observation, config: ScorerConfig
) -> np.ndarray:
    """(K,) NC in {0, 0.5, 1} over steps 0..T-1 against ``obs`` (its first T steps)."""
    k, t = states.shape[:2]
    nc = np.ones(k)
    if len(obs.ids) == 0:
        return nc
    pk, pn = _candidate_pairs(coords[:, :, CENTER], obs, t, np.zeros(k))
    if len(pk) == 0:
        return nc
    pk_t, pn_t = np.repeat(pk, t), np.repeat(pn, t)
    tt = np.tile(np.arange(t), len(pk))
    d = np.hypot(*(coords[pk_t, tt, CENTER] - obs.centroids[pn_t, tt]).T)
    near = obs.present[pn_t, tt] & (d <= ego_geometry.CIRCUMRADIUS + obs.radius[pn_t])
    pk_t, pn_t, tt = pk_t[near], pn_t[near], tt[near]
    hit = convex_intersects(coords[pk_t, tt, :4], obs.corners[pn_t, tt])
    pk_t, pn_t, tt = pk_t[hit], pn_t[hit], tt[hit]
    if len(pk_t) == 0:
        return nc
    pair = pk_t * len(obs.ids) + pn_t  # events are ordered by (pair, t)
    first = np.r_[True, pair[1:] != pair[:-1]]
    ek, en, et = pk_t[first], pn_t[first], tt[first]
    st = states[ek, et]
    stopped_ego = np.hypot(st[:, VX], st[:, VY]) <= config.collision_stopped_speed
    stopped_track = ~obs.is_agent[en] | (obs.speed[en] <= config.collision_stopped_speed)
    behind = _angle_deg(st, obs.centroids[en, et]) > config.behind_angle_deg
    bumper = coords[ek, et][:, [FL, FR]]
    front = convex_intersects(bumper, obs.corners[en, et])
    lateral_fault = areas.multiple_lanes[ek, et] | areas.non_drivable[ek, et]
    active = ~stopped_ego & ~stopped_track & ~behind
    at_fault = ~stopped_ego & (stopped_track | (active & (front | lateral_fault)))
    score = np.where(obs.is_agent[en], 0.0, config.static_collision_score)
    np.minimum.at(nc, ek[at_fault], score[at_fault])
    return nc


def time_to_collision(
    states: np.ndarray, coords: np.ndarray, areas: EgoAreas, obs: Observation, last_step: int, config: ScorerConfig
) -> np.ndarray:
    """(K,) TTC in {0, 1}: loop t = 0..last_step, projections ``config.ttc_future_steps`` (0.1 s steps)."""
    k = states.shape[0]
    ttc = np.ones(k)
    if len(obs.ids) == 0:
        return ttc
    offsets = np.asarray(config.ttc_future_steps, dtype=np.int64)
    steps = np.arange(last_step + 1)
    speed = np.hypot(states[..., VX], states[..., VY])  # (K, T)
    heading = states[..., HEADING]
    dist = speed * config.dt
    margin = dist[:, steps].max(axis=1) * offsets.max()
    centers = coords[:, : last_step + 1, CENTER]
    pk, pn = _candidate_pairs(centers, obs, min(obs.num_steps, last_step + 1 + offsets.max()), margin)
    if len(pk) == 0:
        return ttc
    # Dense (pair, t, offset) distance prefilter, then exact SAT on the survivors.
    t_idx = steps[:, None] + offsets[None, :]  # (T, F)
    valid_tf = t_idx < obs.num_steps
    t_idx = np.minimum(t_idx, obs.num_steps - 1)
    shift = dist[pk][:, steps, None] * offsets[None, None, :]  # (P, T, F)
    cos_h, sin_h = np.cos(heading[pk][:, steps]), np.sin(heading[pk][:, steps])
    ctr = coords[pk][:, steps, CENTER]  # (P, T, 2)
    ax_ = obs.centroids[pn][:, t_idx]  # (P, T, F, 2)
    dxx = ctr[:, :, None, 0] + shift * cos_h[:, :, None] - ax_[..., 0]
    dyy = ctr[:, :, None, 1] + shift * sin_h[:, :, None] - ax_[..., 1]
    reach = (ego_geometry.CIRCUMRADIUS + obs.radius[pn])[:, None, None]
    keep = (
        (dxx * dxx + dyy * dyy <= reach * reach)
        & obs.present[pn][:, t_idx]
        & valid_tf[None]
        & (speed[pk][:, steps] >= config.stopped_speed_threshold)[:, :, None]
    )
    pi, te, fi = np.nonzero(keep)  # C order = (pair, t, offset) = NAVSIM loop order per pair
    pk_e, pn_e = pk[pi], pn[pi]
    fe = offsets[fi]
    step = te + fe
    sh = shift[pi, te, fi]
    off = np.stack([sh * cos_h[pi, te], sh * sin_h[pi, te]], axis=1)
    box = coords[pk_e, te, :4] + off[:, None, :]
    hit = convex_intersects(box, obs.corners[pn_e, step])
    pk_e, pn_e, te, step = pk_e[hit], pn_e[hit], te[hit], step[hit]
    if len(pk_e) == 0:
        return ttc
    pair = pk_e * len(obs.ids) + pn_e  # ordered by (pair, t, offset) = NAVSIM loop order per pair
    first = np.r_[True, pair[1:] != pair[:-1]]
    ek, en, et, es = pk_e[first], pn_e[first], te[first], step[first]
    angle = _angle_deg(states[ek, et], obs.centroids[en, es])
    risky_area = areas.multiple_lanes[ek, et] | areas.non_drivable[ek, et] | areas.rear_in_intersection[ek, et]
    violation = (angle < config.ahead_angle_deg) | (risky_area & ~(angle > config.behind_angle_deg))
    ttc[ek[violation]] = 0.0
    return ttc


def traffic_light_compliance(coords: np.ndarray, red: RedLights) -> np.ndarray:
    """(K,) TLC in {0, 1}: 0 if the ego box touches an active red-light polygon at any step."""
    k, t = coords.shape[:2]
    tlc = np.ones(k)
    corners = coords[:, :, :4]
    lo, hi = corners.min(axis=2), corners.max(axis=2)  # (K, T, 2)
    for j, ring in enumerate(red.rings):
        b = red.bbox[j]
        cand = (
            red.active[j][None, :t]
            & (lo[..., 0] <= b[2]) & (hi[..., 0] >= b[0]) & (lo[..., 1] <= b[3]) & (hi[..., 1] >= b[1])
        )
        kk, ts = np.nonzero(cand)
        if len(kk) == 0:
            continue
        hit = polygon_intersects_boxes(ring, corners[kk, ts], red.indices[j])
        tlc[kk[hit]] = 0.0
    return tlc
