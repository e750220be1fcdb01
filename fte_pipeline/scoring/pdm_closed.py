"""PDM-Closed reference planner (NAVSIM metric caching) for EP normalisation.

15 proposals = 3 paths (route centerline shifted laterally by ``pdm_lateral_offsets``) x 5 IDM target
speeds (``pdm_speed_fractions`` x the speed limit; our maps have none, so NAVSIM's fallback 15 m/s is
used). Each proposal's longitudinal profile comes from IDM behind the nearest object ahead on the path,
objects forecast at constant velocity from their t0 state, red route lanes (at t0) being static objects. Proposals are LQR-simulated, scored with
this scorer (HEAD metrics, no history => HC 1, EP normalised over all proposals, EC excluded), and the
best proposal's simulated poses are the reference path.
"""

from __future__ import annotations

import numba
import numpy as np

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scoring import aggregate, ego_geometry
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import SceneContext
from fte_pipeline.scoring.metrics.evaluate import raw_metrics
from fte_pipeline.scoring.simulation import DT, NUM_STEPS, VX, VY, simulate

IDM_EXPONENT = 10.0
FRONT_LENGTH = ego_geometry.HALF_LENGTH + ego_geometry.REAR_AXLE_TO_CENTER  # rear axle -> front bumper


def _path_geometry(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex unwrapped heading (..., C) and cumulative arc length (..., C), m, of (..., C, 2) polylines."""
    d = np.diff(points, axis=-2)
    seg_h = np.arctan2(d[..., 1], d[..., 0])
    heading = np.unwrap(np.concatenate([seg_h, seg_h[..., -1:]], axis=-1), axis=-1)
    arc = np.cumsum(np.hypot(d[..., 0], d[..., 1]), axis=-1)
    return heading, np.concatenate([np.zeros(arc.shape[:-1] + (1,)), arc], axis=-1)


def _sample(points: np.ndarray, heading: np.ndarray, progress: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(..., 3) poses at arc lengths ``s`` (clamped to the path)."""
    s = np.clip(s, 0.0, progress[-1])
    x = np.interp(s, progress, points[:, 0])
    y = np.interp(s, progress, points[:, 1])
    h = wrap_angle(np.interp(s, progress, heading))
    return np.stack([x, y, h], axis=-1)


@numba.njit(cache=True)
def _nearest_vertex(points, centres):
    """For each of M centres (M, 2): index (M,) of the first nearest of the C path vertices (C, 2) and its
    distance (M,), m."""
    n_c = centres.shape[0]
    nearest = np.zeros(n_c, np.int64)
    dist = np.full(n_c, np.inf)
    for m in range(n_c):
        for i in range(points.shape[0]):
            d = np.hypot(points[i, 0] - centres[m, 0], points[i, 1] - centres[m, 1])
            if d < dist[m]:
                nearest[m], dist[m] = i, d
    return nearest, dist


def _lead_objects(ctx: SceneContext, points: np.ndarray, heading: np.ndarray, progress: np.ndarray):
    """Along-path start position (M,), speed (M,) and half length (M,) of what IDM must stay behind: objects
    on the path at t0 and, like NAVSIM's PDM-Closed, red route lane polygons (static, at their first path point)."""
    obs = ctx.obs_v2
    at0 = obs.present[:, 0]
    s_obj, v_obj, half = np.zeros(0), np.zeros(0), np.zeros(0)
    if at0.any():
        c = np.ascontiguousarray(obs.centroids[at0, 0])
        nearest, dist = _nearest_vertex(np.ascontiguousarray(points, dtype=np.float64), c)
        on_path = dist <= ego_geometry.HALF_WIDTH + obs.radius[at0]
        tangent = np.stack([np.cos(heading[nearest]), np.sin(heading[nearest])], axis=1)
        v_along = np.einsum("mc,mc->m", obs.velocity[at0], tangent)
        s_obj, v_obj, half = progress[nearest][on_path], np.maximum(v_along[on_path], 0.0), obs.radius[at0][on_path]
    red = ctx.red_lights
    stops = []
    for j, index in enumerate(red.indices):
        if not red.active[j, 0]:
            continue
        inside = np.flatnonzero(index.contains_any(points))
        if len(inside):
            stops.append(progress[inside[0]])
    if stops:
        s_obj = np.concatenate([s_obj, stops])
        v_obj = np.concatenate([v_obj, np.zeros(len(stops))])
        half = np.concatenate([half, np.zeros(len(stops))])
    return s_obj, v_obj, half


@numba.njit(cache=True)
def _idm_kernel(s0, v0, targets, lead_s, lead_v, lead_half, accel_max, decel_max, min_gap, headway):
    """(P, 41) IDM progress (Euler, 0.1 s) of P proposals behind constant-velocity lead objects (P, M)."""
    n_p, n_m = lead_s.shape
    out = np.empty((n_p, NUM_STEPS + 1))
    root = 2.0 * np.sqrt(accel_max * decel_max)
    for p in range(n_p):
        s, v = s0[p], v0
        out[p, 0] = s
        for i in range(NUM_STEPS):
            accel = accel_max * (1.0 - (v / targets[p]) ** IDM_EXPONENT)
            gap, lead = np.inf, -1
            for m in range(n_m):
                rear = lead_s[p, m] + lead_v[p, m] * (i * DT) - lead_half[p, m]
                if rear > s and rear - (s + FRONT_LENGTH) < gap:
                    gap, lead = rear - (s + FRONT_LENGTH), m
            if lead >= 0:
                s_star = max(min_gap + v * headway + v * (v - lead_v[p, lead]) / root, 0.0)
                accel -= accel_max * (s_star / max(gap, 1e-3)) ** 2
            accel = min(max(accel, -decel_max), accel_max)
            s = s + v * DT
            v = max(v + accel * DT, 0.0)
            out[p, i + 1] = s
    return out


def _idm_profiles(s0: np.ndarray, v0: float, targets: np.ndarray, lead_s: np.ndarray, lead_v: np.ndarray,
                  lead_half: np.ndarray, config: ScorerConfig) -> np.ndarray:
    """(P, 41) IDM progress of P proposals (start s0 (P,), target speeds (P,)) behind constant-velocity
    lead objects (P, M) (padded with lead_s = inf)."""
    return _idm_kernel(
        np.asarray(s0, dtype=np.float64), float(v0), np.asarray(targets, dtype=np.float64), lead_s, lead_v, lead_half,
        config.pdm_accel_max, config.pdm_decel_max, config.pdm_min_gap, config.pdm_headway,
    )


def pdm_closed_proposals(ctx: SceneContext, config: ScorerConfig) -> np.ndarray:
    """(15, 41, 3) proposal poses (lateral offset major, speed fraction minor)."""
    base = ctx.centerline.points
    heading, _ = _path_geometry(base)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    fractions = np.asarray(config.pdm_speed_fractions, dtype=np.float64)
    v0 = float(np.hypot(ctx.start[VX], ctx.start[VY]))
    offsets = np.asarray(config.pdm_lateral_offsets, dtype=np.float64)
    all_pts = base[None] + offsets[:, None, None] * normal[None]  # (3, C, 2)
    all_h, all_prog = _path_geometry(all_pts)
    paths, starts, leads = [], [], []
    for pts, h, prog in zip(all_pts, all_h, all_prog):
        d = pts - ctx.start[None, :2]
        paths.append((pts, h, prog))
        starts.append(float(prog[np.argmin(np.hypot(d[:, 0], d[:, 1]))]))
        leads.append(_lead_objects(ctx, pts, h, prog))
    n_f, m = len(fractions), max(len(lead[0]) for lead in leads)
    lead_s = np.full((len(paths) * n_f, m), np.inf)
    lead_v, lead_half = np.zeros_like(lead_s), np.zeros_like(lead_s)
    for i, (ls, lv, lh) in enumerate(leads):
        lead_s[i * n_f : (i + 1) * n_f, : len(ls)] = ls
        lead_v[i * n_f : (i + 1) * n_f, : len(ls)] = lv
        lead_half[i * n_f : (i + 1) * n_f, : len(ls)] = lh
    targets = np.tile(config.pdm_fallback_target_speed * fractions, len(paths))
    profile = _idm_profiles(np.repeat(starts, n_f), v0, targets, lead_s, lead_v, lead_half, config)
    return np.concatenate(
        [_sample(pts, h, prog, profile[i * n_f : (i + 1) * n_f]) for i, (pts, h, prog) in enumerate(paths)], axis=0
    )


def pdm_closed_path(ctx: SceneContext, config: ScorerConfig) -> np.ndarray:
    """(41, 3) poses of the best simulated PDM-Closed proposal (the EP reference path)."""
    proposals = pdm_closed_proposals(ctx, config)
    states = simulate(proposals, ctx.start)
    m = raw_metrics(ctx, states, config, use_history=False, with_v1=False)
    mult = m["nc"] * m["dac"] * m["ddc"] * m["tlc"]
    z = float(np.max(m["progress"] * mult))
    ep = np.clip(m["progress"] / z, 0.0, 1.0) if z > config.progress_distance_threshold else np.ones(len(mult))
    cols = {k: m[k] for k in ("nc", "dac", "ddc", "tlc", "ttc", "lk", "hc")}
    cols["ep"] = ep
    cols["ec"] = np.full(len(mult), np.nan)
    score = aggregate.epdms(cols, config)
    return states[int(np.argmax(score)), :, :3].copy()
