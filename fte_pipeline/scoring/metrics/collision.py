"""Object-based sub-metrics: NC (at-fault collisions), TTC, TLC (red lights).

NC and TTC are compiled (numba) loops in NAVSIM's exact order - time, projection, object - with the
per-proposal ignore lists of the official scorer, over all proposals; a per (proposal, object) swept
bounding-box test and a per-step centre-distance test skip pairs that cannot touch before the exact
separating-axis test on the rectangles' edge directions (touching counts as intersecting, like shapely
``intersects``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from fte_pipeline.scoring import ego_geometry
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import RedLights
from fte_pipeline.scoring.map_index import PolygonIndex, box_membership
from fte_pipeline.scoring.metrics.area import EgoAreas
from fte_pipeline.scoring.metrics.geometry import _separated_on_axes, polygon_intersects_boxes
from fte_pipeline.scoring.observation import Observation

FL, FR, CENTER = ego_geometry.FRONT_LEFT, ego_geometry.FRONT_RIGHT, ego_geometry.CENTER
_EGO_REACH = ego_geometry.CIRCUMRADIUS


@numba.njit(cache=True, inline="always")
def _rects_intersect(a, b) -> bool:
    """Closed rectangles a, b (4, 2) (corners in ring order) intersect: SAT on their 2 + 2 edge directions."""
    return not (_separated_on_axes(a, 4, b, 4, a, 2) or _separated_on_axes(a, 4, b, 4, b, 2))


@numba.njit(cache=True, inline="always")
def _segment_meets_rect(seg, rect) -> bool:
    """Closed segment seg (2, 2) meets rectangle rect (4, 2): SAT on the rectangle's 2 axes + the segment normal."""
    return not (_separated_on_axes(seg, 2, rect, 4, rect, 2) or _separated_on_axes(seg, 2, rect, 4, seg, 1))


@numba.njit(cache=True, inline="always")
def _multiple_lanes(coords, r, t, memo, seen, counts, lanes) -> bool:
    """Lazily evaluated MULTIPLE_LANES flag of proposal r at step t (memoised in ``memo``)."""
    if memo[r, t] < 0:
        boxes = coords.reshape(coords.shape[0] * coords.shape[1], coords.shape[2], 2)
        touched, full = box_membership(boxes, r * coords.shape[1] + t, seen, counts, lanes)
        memo[r, t] = 1 if (touched > 1 and not full) else 0
    return memo[r, t] == 1


@numba.njit(cache=True, inline="always")
def _angle_deg(x, y, h, cx, cy) -> float:
    vx, vy = cx - x, cy - y
    norm = math.hypot(vx, vy)
    if norm == 0.0:
        return 0.0
    c = (math.cos(h) * vx + math.sin(h) * vy) / norm
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


@numba.njit(cache=True, inline="always")
def _centre_box(coords, r, t_lo, t_hi, margin) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1), m: the bounding box of rollout r's box centres at steps t_lo..t_hi-1, grown by ``margin``."""
    x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
    for t in range(t_lo, t_hi):
        cx, cy = coords[r, t, CENTER, 0], coords[r, t, CENTER, 1]
        x0, y0, x1, y1 = min(x0, cx), min(y0, cy), max(x1, cx), max(y1, cy)
    return x0 - margin, y0 - margin, x1 + margin, y1 + margin


@numba.njit(cache=True, inline="always")
def _near_objects(coords, r, t_end, margin, alo, ahi, near) -> int:
    """Writes the objects whose swept bounding box comes within ``margin`` of proposal r's box centres over
    steps 0..t_end-1 into ``near``; returns their count."""
    x0, y0, x1, y1 = _centre_box(coords, r, 0, t_end, margin)
    m = 0
    for n in range(alo.shape[0]):
        if x0 <= ahi[n, 0] and x1 >= alo[n, 0] and y0 <= ahi[n, 1] and y1 >= alo[n, 1]:
            near[m] = n
            m += 1
    return m


#: Extra margin (m) of NC's chunk prefilter: an object is skipped over a chunk only if its boxes are farther than
#: this beyond the reach of every ego centre of the chunk, so the per-step distance test would skip it too.
_NC_CHUNK_MARGIN = 1e-6


@numba.njit(cache=True, inline="always")
def _objects_meeting_box(bx0, by0, bx1, by1, near, n_near, windows, c, out) -> int:
    """How many of the objects ``near[:n_near]`` have a window ``windows[c, n]`` = (x0, y0, x1, y1), m, of chunk or
    step ``c`` that meets the box [bx0, bx1] x [by0, by1]; writes their indices, in ``near``'s order, to ``out``."""
    n_out = 0
    for i in range(n_near):
        n = near[i]
        if bx0 <= windows[c, n, 2] and bx1 >= windows[c, n, 0] and by0 <= windows[c, n, 3] and by1 >= windows[c, n, 1]:
            out[n_out] = n
            n_out += 1
    return n_out


@numba.njit(cache=True)
def nc_chunk_windows(cent: np.ndarray, present: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(C, N, 4) per chunk of :data:`TTC_CHUNK` steps (of all the observation's steps) and object: the bounding box
    of its circumcircles at its present steps of the chunk (NC's prefilter; per scene, independent of the
    candidates)."""
    n_obj, n_steps = cent.shape[0], cent.shape[1]
    out = np.empty(((n_steps + TTC_CHUNK - 1) // TTC_CHUNK, n_obj, 4))
    for n in range(n_obj):
        for c in range(out.shape[0]):
            x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
            for s in range(c * TTC_CHUNK, min((c + 1) * TTC_CHUNK, n_steps)):
                if present[n, s]:
                    x0, y0 = min(x0, cent[n, s, 0] - radius[n]), min(y0, cent[n, s, 1] - radius[n])
                    x1, y1 = max(x1, cent[n, s, 0] + radius[n]), max(y1, cent[n, s, 1] + radius[n])
            out[c, n, 0], out[c, n, 1], out[c, n, 2], out[c, n, 3] = x0, y0, x1, y1
    return out


@numba.njit(cache=True)
def nc_kernel(states, coords, non_drivable, memo, lanes, corners, cent, present, radius, is_agent, speed, alo, ahi,
              nc_chunk, stopped, behind_deg, static_score, reach):
    """(K,) NC; ``nc_chunk`` = :func:`nc_chunk_windows` of the observation: per chunk of steps only the near
    objects whose chunk window comes within reach of the chunk's ego centres are tried (the others are farther
    than reach + radius at every step of the chunk, which the per-step test skips)."""
    k, t_n = states.shape[0], states.shape[1]
    n_obj = corners.shape[0]
    out = np.ones(k)
    ignore = np.zeros(n_obj, dtype=np.bool_)
    near = np.empty(n_obj, dtype=np.int64)
    chunk_near = np.empty(n_obj, dtype=np.int64)
    bumper = np.empty((2, 2))
    seen = np.empty(256, dtype=np.int64)
    counts = np.empty(256, dtype=np.int64)
    grow = reach + _NC_CHUNK_MARGIN
    for r in range(k):
        ignore[:] = False
        n_near = _near_objects(coords, r, t_n, reach, alo, ahi, near)
        n_chunk = 0
        for t in range(t_n):
            if t % TTC_CHUNK == 0:  # the near objects whose chunk windows come within reach, in order
                bx0, by0, bx1, by1 = _centre_box(coords, r, t, min(t + TTC_CHUNK, t_n), grow)
                n_chunk = _objects_meeting_box(bx0, by0, bx1, by1, near, n_near, nc_chunk, t // TTC_CHUNK, chunk_near)
            ex, ey = coords[r, t, CENTER, 0], coords[r, t, CENTER, 1]
            for i in range(n_chunk):
                n = chunk_near[i]
                if ignore[n] or not present[n, t]:
                    continue
                lim = reach + radius[n]
                if (ex - cent[n, t, 0]) ** 2 + (ey - cent[n, t, 1]) ** 2 > lim * lim:
                    continue
                if not _rects_intersect(coords[r, t], corners[n, t]):
                    continue
                st = states[r, t]
                if math.hypot(st[3], st[4]) <= stopped:  # STOPPED_EGO
                    ignore[n] = True
                    continue
                if not is_agent[n] or speed[n] <= stopped:  # STOPPED_TRACK
                    at_fault = True
                elif _angle_deg(st[0], st[1], st[2], cent[n, t, 0], cent[n, t, 1]) > behind_deg:  # ACTIVE_REAR
                    at_fault = False
                else:
                    bumper[0] = coords[r, t, FL]
                    bumper[1] = coords[r, t, FR]
                    at_fault = (  # ACTIVE_FRONT, or ACTIVE_LATERAL while in multiple lanes / off the drivable area
                        _segment_meets_rect(bumper, corners[n, t])
                        or non_drivable[r, t]
                        or _multiple_lanes(coords, r, t, memo, seen, counts, lanes)
                    )
                if at_fault:
                    out[r] = min(out[r], 0.0 if is_agent[n] else static_score)
                else:
                    ignore[n] = True
    return out


@numba.njit(cache=True)
def ttc_windows(cent, present, radius, last_step, f_max):
    """(last_step + 1, N, 4) per step t and object: the bounding box (x0, y0, x1, y1) of its boxes' circumcircles
    over steps t .. t + f_max (TTC's conservative prefilter; per scene, independent of the candidates; step-major,
    as the TTC loop reads it; a window depends on its step only, so a shorter loop's windows are a prefix).

    The steps split into runs of f_max + 1; a window is the union of the part of its first run from t and of the
    next run's up to t + f_max (van Herk / Gil-Werman): running bounds from each run's end and from its start,
    the same min / max of the same values in another order, objects side by side."""
    n_obj, n_steps = cent.shape[0], cent.shape[1]
    width = f_max + 1
    head = np.empty((n_steps, n_obj, 4))  # bounds from the start of the step's run to the step
    tail = np.empty((n_steps, n_obj, 4))  # bounds from the step to the end of its run
    for n in range(n_obj):  # first each step's circumcircle bounds (inf / -inf where absent)
        r = radius[n]
        for s in range(n_steps):
            x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
            if present[n, s]:
                x0, y0, x1, y1 = cent[n, s, 0] - r, cent[n, s, 1] - r, cent[n, s, 0] + r, cent[n, s, 1] + r
            head[s, n, 0], head[s, n, 1], head[s, n, 2], head[s, n, 3] = x0, y0, x1, y1
            tail[s, n, 0], tail[s, n, 1], tail[s, n, 2], tail[s, n, 3] = x0, y0, x1, y1
    for lo in range(0, n_steps, width):
        hi = min(lo + width, n_steps) - 1
        for s in range(lo + 1, hi + 1):
            for n in range(n_obj):
                for d in range(2):
                    head[s, n, d] = min(head[s - 1, n, d], head[s, n, d])
                    head[s, n, d + 2] = max(head[s - 1, n, d + 2], head[s, n, d + 2])
        for s in range(hi - 1, lo - 1, -1):
            for n in range(n_obj):
                for d in range(2):
                    tail[s, n, d] = min(tail[s + 1, n, d], tail[s, n, d])
                    tail[s, n, d + 2] = max(tail[s + 1, n, d + 2], tail[s, n, d + 2])
    win = np.empty((last_step + 1, n_obj, 4))
    for t in range(last_step + 1):
        e = min(t + f_max, n_steps - 1)
        for n in range(n_obj):
            for d in range(2):
                if t >= n_steps:  # past the last step: no box
                    win[t, n, d], win[t, n, d + 2] = np.inf, -np.inf
                elif e // width != t // width:  # the window ends in the next run
                    win[t, n, d] = min(tail[t, n, d], head[e, n, d])
                    win[t, n, d + 2] = max(tail[t, n, d + 2], head[e, n, d + 2])
                else:
                    win[t, n, d], win[t, n, d + 2] = tail[t, n, d], tail[t, n, d + 2]
    return win


#: Steps per TTC chunk: an object is tried at the steps of a chunk only if its windows over the chunk meet the
#: boxes the ego's projections sweep over it (a conservative prefilter of the per-step test).
TTC_CHUNK = 8


@numba.njit(cache=True)
def chunk_windows(win):
    """(C, N, 4) per chunk of :data:`TTC_CHUNK` steps and object: the bounding box of its :func:`ttc_windows` boxes
    ``win`` (T, N, 4) over the chunk's steps (inf / -inf where it has none)."""
    n_t, n_obj = win.shape[0], win.shape[1]
    n_chunks = (n_t + TTC_CHUNK - 1) // TTC_CHUNK
    out = np.empty((n_chunks, n_obj, 4))
    for c in range(n_chunks):
        for n in range(n_obj):
            x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
            for t in range(c * TTC_CHUNK, min((c + 1) * TTC_CHUNK, n_t)):
                x0, y0 = min(x0, win[t, n, 0]), min(y0, win[t, n, 1])
                x1, y1 = max(x1, win[t, n, 2]), max(y1, win[t, n, 3])
            out[c, n, 0], out[c, n, 1], out[c, n, 2], out[c, n, 3] = x0, y0, x1, y1
    return out


@numba.njit(cache=True, inline="always")
def _swept_box(coords, r, t, v, ch, sh, f_max, dt, reach):
    """(x0, y0, x1, y1): the box swept by proposal r's centre at step t projected ``f_max`` steps of ``dt`` s ahead
    at speed v along (ch, sh), grown by ``reach``."""
    cx, cy = coords[r, t, CENTER, 0], coords[r, t, CENTER, 1]
    ex1, ey1 = cx + v * f_max * dt * ch, cy + v * f_max * dt * sh
    return min(cx, ex1) - reach, min(cy, ey1) - reach, max(cx, ex1) + reach, max(cy, ey1) + reach


@numba.njit(cache=True)
def ego_motion(states):
    """(speed, cos heading, sin heading), each (K, T), of (K, T, 11) states: what :func:`ttc_kernel` steps with
    (the scorer's fused pass passes the tracker's own values, the same bits)."""
    k, t_n = states.shape[0], states.shape[1]
    speed, cos_h, sin_h = np.empty((k, t_n)), np.empty((k, t_n)), np.empty((k, t_n))
    for r in range(k):
        for t in range(t_n):
            speed[r, t] = math.hypot(states[r, t, 3], states[r, t, 4])
            cos_h[r, t], sin_h[r, t] = math.cos(states[r, t, 2]), math.sin(states[r, t, 2])
    return speed, cos_h, sin_h


@numba.njit(cache=True)
def ttc_kernel(states, speed, cos_h, sin_h, coords, non_drivable, rear_in_intersection, memo, lanes, corners, cent,
               present, radius, alo, ahi, win, win_chunk, last_step, offsets, dt, stopped, ahead_deg, behind_deg, reach):
    """(K,) TTC; ``speed``, ``cos_h``, ``sin_h`` = :func:`ego_motion` of ``states``; ``win`` = :func:`ttc_windows`
    (..., last_step, max(offsets)), ``win_chunk`` = :func:`chunk_windows` of it."""
    k = states.shape[0]
    n_obj, n_steps = corners.shape[0], corners.shape[1]
    out = np.ones(k)
    ignore = np.zeros(n_obj, dtype=np.bool_)
    near = np.empty(n_obj, dtype=np.int64)
    box = np.empty((4, 2))
    seen = np.empty(256, dtype=np.int64)
    counts = np.empty(256, dtype=np.int64)
    f_max = 0
    for f in offsets:
        f_max = max(f_max, f)
    cand = np.empty(n_obj, dtype=np.int64)
    chunk_near = np.empty(n_obj, dtype=np.int64)
    for r in range(k):
        ignore[:] = False
        v_max = 0.0
        for t in range(last_step + 1):
            v_max = max(v_max, speed[r, t])
        n_near = _near_objects(coords, r, last_step + 1, reach + v_max * dt * f_max, alo, ahi, near)
        done = False
        n_chunk = 0
        for t in range(last_step + 1):
            if t % TTC_CHUNK == 0:  # the near objects whose chunk windows meet the chunk's swept boxes, in order
                bx0, by0, bx1, by1 = np.inf, np.inf, -np.inf, -np.inf
                for u in range(t, min(t + TTC_CHUNK, last_step + 1)):
                    if speed[r, u] < stopped:
                        continue
                    ux0, uy0, ux1, uy1 = _swept_box(coords, r, u, speed[r, u], cos_h[r, u], sin_h[r, u], f_max, dt,
                                                    reach)
                    bx0, by0, bx1, by1 = min(bx0, ux0), min(by0, uy0), max(bx1, ux1), max(by1, uy1)
                n_chunk = _objects_meeting_box(bx0, by0, bx1, by1, near, n_near, win_chunk, t // TTC_CHUNK, chunk_near)
            x, y, h = states[r, t, 0], states[r, t, 1], states[r, t, 2]
            v = speed[r, t]
            if v < stopped or n_chunk == 0:
                continue
            ch, sh = cos_h[r, t], sin_h[r, t]
            # objects whose window box meets the box swept by the projected ego centre (+ reach) at this t
            cx, cy = coords[r, t, CENTER, 0], coords[r, t, CENTER, 1]
            sx0, sy0, sx1, sy1 = _swept_box(coords, r, t, v, ch, sh, f_max, dt, reach)
            n_cand = _objects_meeting_box(sx0, sy0, sx1, sy1, chunk_near, n_chunk, win, t, cand)
            if n_cand == 0:
                continue
            for f in offsets:
                s = t + f
                if s >= n_steps:
                    continue
                d = v * f * dt
                for p in range(4):
                    box[p, 0] = coords[r, t, p, 0] + d * ch
                    box[p, 1] = coords[r, t, p, 1] + d * sh
                ex, ey = cx + d * ch, cy + d * sh
                for i in range(n_cand):
                    n = cand[i]
                    if ignore[n] or not present[n, s]:
                        continue
                    lim = reach + radius[n]
                    if (ex - cent[n, s, 0]) ** 2 + (ey - cent[n, s, 1]) ** 2 > lim * lim:
                        continue
                    if not _rects_intersect(box, corners[n, s]):
                        continue
                    ang = _angle_deg(x, y, h, cent[n, s, 0], cent[n, s, 1])
                    if ang < ahead_deg or (not ang > behind_deg and (
                        non_drivable[r, t] or rear_in_intersection[r, t]
                        or _multiple_lanes(coords, r, t, memo, seen, counts, lanes)
                    )):
                        out[r] = 0.0
                        done = True
                        break
                    ignore[n] = True
                if done:
                    break
            if done:
                break
    return out


def no_at_fault_collisions(
    states: np.ndarray, coords: np.ndarray, areas: EgoAreas, obs: Observation, lanes: PolygonIndex, config: ScorerConfig
) -> np.ndarray:
    """(K,) NC in {0, 0.5, 1} over steps 0..T-1 against ``obs`` (its first T steps)."""
    k, t = states.shape[:2]
    if len(obs.ids) == 0:
        return np.ones(k)
    return nc_kernel(
        states, coords, areas.non_drivable, areas.multi_memo, lanes.arrays(), obs.corners, obs.centroids, obs.present,
        obs.radius, obs.is_agent, obs.speed, obs.bounds_lo, obs.bounds_hi,
        nc_chunk_windows(obs.centroids, obs.present, obs.radius), config.collision_stopped_speed,
        config.behind_angle_deg, config.static_collision_score, _EGO_REACH,
    )


def time_to_collision(
    states: np.ndarray, coords: np.ndarray, areas: EgoAreas, obs: Observation, lanes: PolygonIndex, last_step: int,
    config: ScorerConfig,
) -> np.ndarray:
    """(K,) TTC in {0, 1}: loop t = 0..last_step, projections ``config.ttc_future_steps`` (0.1 s steps)."""
    k = states.shape[0]
    if len(obs.ids) == 0:
        return np.ones(k)
    offsets = np.asarray(config.ttc_future_steps, dtype=np.int64)
    win = ttc_windows(obs.centroids, obs.present, obs.radius, last_step, int(offsets.max()))
    return ttc_kernel(
        states, *ego_motion(states), coords, areas.non_drivable, areas.rear_in_intersection, areas.multi_memo, lanes.arrays(),
        obs.corners, obs.centroids, obs.present, obs.radius,
        obs.bounds_lo, obs.bounds_hi, win, chunk_windows(win), last_step, offsets, config.dt,
        config.stopped_speed_threshold, config.ahead_angle_deg, config.behind_angle_deg, _EGO_REACH,
    )


def traffic_light_compliance(coords: np.ndarray, red: RedLights) -> np.ndarray:
    """(K,) TLC in {0, 1}: 0 if the ego box touches an active red-light polygon at any step."""
    k, t = coords.shape[:2]
    tlc = np.ones(k)
    if not red.rings:
        return tlc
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
