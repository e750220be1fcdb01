"""The scorer's per-call fast path: K candidates -> every score column in three compiled passes.

1. :func:`_prepare` (numba): 0.5 s poses -> 0.1 s reference poses, their per-step projected displacements
   and heading changes (the LQR fit's inputs);
2. the velocity fit, ``proj @ operator.T`` in numpy: the same BLAS call as :func:`simulation.fit_profiles`,
   so the rollouts are bit-identical to it (a compiled loop would sum in another order);
3. :func:`_rollout_raw` (numba): curvature fit, LQR tracking, ego boxes, map flags, NC / TTC (both
   observations), DAC, DDC, TLC, LK, EP progress, HC and C, per rollout, into a (RAW, K) table; then
   :func:`_columns_kernel`: EP normalisation, PDMS, the human filter and EPDMS into the (18, K) columns.

Per scene, :func:`kernel_args` packs the context's arrays (map indices, observations with their TTC
prefilter windows, red lights, centerline, history, Savitzky-Golay bands) once, cached on the context.
Every step follows :mod:`metrics.evaluate` and :func:`api._columns` operation by operation (the same
compiled sub-kernels where there are some), so the columns equal theirs bit for bit (tests compare both).
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

from fte_pipeline.scoring import ego_geometry
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import SceneContext
from fte_pipeline.scoring.map_index import PolygonIndex, _any_kernel, _any_of_kernel, _beyond_point, _pip, _project_kernel
from fte_pipeline.scoring.metrics import comfort
from fte_pipeline.scoring.metrics.collision import chunk_windows, nc_chunk_windows, nc_kernel, ttc_kernel, ttc_windows
from fte_pipeline.scoring.observation import Observation
from fte_pipeline.scoring.simulation import (
    AX, AY, HEADING, KNOT_STRIDE, NUM_STATE, YAW_ACCEL, YAW_RATE, _curvature_fit, _hypot, _track_trig,
    _unwrap_correction, _velocity_fit_operator, _wrap,
)

#: Rows of the raw table (HEAD, then v1.1), as in ``metrics.evaluate.raw_metrics``.
RAW = ("nc", "dac", "ddc", "tlc", "ttc", "lk", "hc", "progress", "nc_v1", "ddc_v1", "ttc_v1", "c")
NC, DAC, DDC, TLC, TTC, LK, HC, PROGRESS, NC_V1, DDC_V1, TTC_V1, C = range(len(RAW))
#: Rows of the column table: ``api.SCORE_COLUMNS``.
COLUMNS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "c", "hc", "lk", "ec", "pdms", "epdms",
           "nc_v1", "dac_v1", "ddc_v1", "ep_v1", "ttc_v1", "c_v1")
#: Index of EC in a :func:`raw_vector` (after the RAW rows).
_EC = len(RAW)
_CENTER, _FL, _FR = ego_geometry.CENTER, ego_geometry.FRONT_LEFT, ego_geometry.FRONT_RIGHT
#: (window, poly, deriv) of the HEAD HC filters (v1.1 C: see :func:`kernel_args`, its windows span the rollout).
_SG_HC = ((8, 2, 0), (15, 2, 1), (5, 3, 2), (5, 2, 1))


# ---------------------------------------------------------------------------------------------- per scene
def _observation_args(obs: Observation, last_steps: tuple[int, ...], config: ScorerConfig) -> list[tuple]:
    """The NC / TTC arguments of ``obs`` for each TTC loop end ``last_steps`` (one observation serves both
    versions in PDM-Closed's forecast context): the TTC windows once, to the latest, a prefix for the others."""
    win = ttc_windows(obs.centroids, obs.present, obs.radius, max(last_steps), max(config.ttc_future_steps))
    nc_chunk = nc_chunk_windows(obs.centroids, obs.present, obs.radius)
    fields = (obs.corners, obs.centroids, obs.present, obs.radius, obs.is_agent, obs.speed, obs.bounds_lo,
              obs.bounds_hi)
    return [fields + (win[:last + 1], chunk_windows(win[:last + 1]), nc_chunk, len(obs.ids)) for last in last_steps]


def _band_layout(coef: np.ndarray, start: np.ndarray) -> tuple:
    """A :func:`comfort.savgol_bands` band as :func:`_apply` takes it: (coef.T (w, n), start (n,), segments
    (G, 3) int64 [first row, end row, step]): maximal row runs whose window starts are equal (step 0: the
    polynomial fits at either end) or advance by one row per row (step 1: the centred interior fits)."""
    segments, i, n = [], 0, len(start)
    while i < n:
        step = 1 if i + 1 < n and start[i + 1] == start[i] + 1 else 0
        j = i + 1
        while j < n and start[j] == start[j - 1] + step:
            j += 1
        segments.append((i, j, step))
        i = j
    coef_t, runs = np.ascontiguousarray(coef.T), np.array(segments, dtype=np.int64).reshape(-1, 3)
    coef_t.flags.writeable = runs.flags.writeable = False
    return coef_t, start, runs


@functools.lru_cache(maxsize=None)
def _bands(n: int, filters: tuple) -> tuple:
    """:func:`_band_layout` bands of length-``n`` filters ((window, poly, deriv), ...); shared, read-only."""
    return tuple(_band_layout(*comfort.savgol_bands(n, *f)) for f in filters)


@functools.cache
def _no_rings() -> tuple:
    """The index arrays of an empty ring set (most scenes have no red light on their route); shared."""
    return PolygonIndex.build([], cell=0.5).arrays()


def kernel_args(ctx: SceneContext, config: ScorerConfig) -> tuple:
    """The per-scene argument tuple of :func:`_rollout_raw` (built once per (context, config), cached on it)."""
    cache = ctx.__dict__.setdefault("_kernel_args", {})
    if config not in cache:
        red = ctx.red_lights
        rings = [np.asarray(r, dtype=np.float64) for r in red.rings]
        ring_index = PolygonIndex.build([[r] for r in rings], cell=0.5).arrays() if rings else _no_rings()
        ring_pts = np.concatenate(rings) if rings else np.zeros((0, 2))
        ring_start = np.cumsum([0] + [len(r) for r in rings], dtype=np.int64)
        cl = ctx.centerline
        n_steps = config.num_steps + 1
        last_v2, last_v1 = config.ttc_last_step_v2, config.ttc_last_step_v1
        if ctx.obs_v2 is ctx.obs_v1:
            obs_args = _observation_args(ctx.obs_v1, (last_v2, last_v1), config)
        else:
            obs_args = [*_observation_args(ctx.obs_v2, (last_v2,), config),
                        *_observation_args(ctx.obs_v1, (last_v1,), config)]
        cache[config] = (
            ctx.drivable.arrays() + (ctx.drivable.union,),
            ctx.lanes.arrays(), np.asarray(ctx.lane_on_route, dtype=np.bool_),
            ctx.intersections.arrays() + (ctx.intersections.union,),
            (cl.points, cl.progress, cl.threshold, cl.origin, cl.cell, cl.nx, cl.ny, cl.cell_start, cl.cell_seg),
            *obs_args,
            (ring_index, ring_pts, ring_start, np.asarray(red.bbox, dtype=np.float64).reshape(-1, 4),
             np.asarray(red.active, dtype=np.bool_).reshape(-1, red.active.shape[-1]), len(rings)),
            np.ascontiguousarray(ctx.history, dtype=np.float64),
            _bands(n_steps, ((n_steps, 2, 0), (8, 2, 0), (n_steps, 2, 1), (5, 3, 2), (5, 2, 1))),
            _bands(len(ctx.history) + n_steps, _SG_HC),
            np.array([config.collision_stopped_speed, config.behind_angle_deg, config.static_collision_score,
                      config.stopped_speed_threshold, config.ahead_angle_deg, config.dt,
                      config.ddc_compliance_threshold, config.ddc_violation_threshold]),
            np.array([config.ddc_horizon_steps, config.lane_keeping_steps, config.ttc_last_step_v2,
                      config.ttc_last_step_v1], dtype=np.int64),
            np.asarray(config.ttc_future_steps, dtype=np.int64),
        )
    return cache[config]


# ---------------------------------------------------------------------------------------------- rollouts
@numba.njit(cache=True)
def _prepare(poses, start):
    """(K, 8, 3) poses at 0.5 s -> (K, 41, 3) reference poses (``simulation.interpolate_poses`` from the start
    pose) and the fit inputs of ``simulation.fit_profiles``: projected displacements and wrapped heading
    differences, both (K, 40); then the cosines and sines (K, 40) of the reference headings they use."""
    k, n_knots = poses.shape[0], poses.shape[1] + 1
    n = (n_knots - 1) * KNOT_STRIDE + 1
    ref = np.empty((k, n, 3))
    knots = np.empty((n_knots, 3))
    for r in range(k):
        for c in range(3):
            knots[0, c] = start[c]
        for i in range(1, n_knots):
            for c in range(3):
                knots[i, c] = poses[r, i - 1, c]
        # numpy.unwrap of the knot headings (period 2 pi, discontinuity pi), operation by operation
        acc = 0.0
        prev = knots[0, 2]
        for i in range(1, n_knots):
            dd = knots[i, 2] - prev
            prev = knots[i, 2]
            acc += _unwrap_correction(dd)
            knots[i, 2] = knots[i, 2] + acc
        for i in range(n_knots - 1):
            for j in range(KNOT_STRIDE):
                frac = j / KNOT_STRIDE
                for c in range(3):
                    ref[r, i * KNOT_STRIDE + j, c] = knots[i, c] + (knots[i + 1, c] - knots[i, c]) * frac
        for c in range(3):
            ref[r, n - 1, c] = knots[n_knots - 1, c]
        for t in range(n):
            ref[r, t, 2] = _wrap(ref[r, t, 2])
    return (ref,) + _fit_inputs(ref)


@numba.njit(cache=True)
def _fit_inputs(ref):
    """Projected displacements and wrapped heading differences (K, 40) of (K, 41, 3) reference poses, and the
    cosines / sines (K, 40) of the headings the projections use (the tracker reuses them)."""
    k, n = ref.shape[0], ref.shape[1]
    proj = np.empty((k, n - 1))
    dpsi = np.empty((k, n - 1))
    cos_ref = np.empty((k, n - 1))
    sin_ref = np.empty((k, n - 1))
    for r in range(k):
        for t in range(n - 1):
            psi = ref[r, t, 2]
            c, s = np.cos(psi), np.sin(psi)
            cos_ref[r, t], sin_ref[r, t] = c, s
            proj[r, t] = c * (ref[r, t + 1, 0] - ref[r, t, 0]) + s * (ref[r, t + 1, 1] - ref[r, t, 1])
            dpsi[r, t] = _wrap(ref[r, t + 1, 2] - ref[r, t, 2])
    return proj, dpsi, cos_ref, sin_ref


# ---------------------------------------------------------------------------------------------- metrics
@numba.njit(cache=True, inline="always")
def _apply(band, x, out):
    """out_i = sum_j coef[i, j] x[start_i + j] for a :func:`_band_layout` band, each sum from 0.0 in j order
    (the bits of a plain loop per row); the loop runs j outer over contiguous row runs of ``coef.T`` so that
    the rows of a run are summed side by side (vector lanes, no reordering within a row)."""
    coef_t, start, segments = band
    w, n = coef_t.shape[0], coef_t.shape[1]
    for i in range(n):
        out[i] = 0.0
    if segments.shape[0] == 1 and segments[0, 2] == 0:  # one window for every row (the v1.1 comfort filters)
        s = start[0]
        for j in range(w):
            xv = x[s + j]
            for i in range(n):
                out[i] += coef_t[j, i] * xv
        return
    for j in range(w):
        for g in range(segments.shape[0]):
            lo, hi, step = segments[g, 0], segments[g, 1], segments[g, 2]
            o = out[lo:hi]
            c = coef_t[j, lo:hi]
            s = start[lo] + j
            if step == 0:
                xv = x[s]
                for i in range(hi - lo):
                    o[i] += c[i] * xv
            else:
                xs = x[s:s + hi - lo]
                for i in range(hi - lo):
                    o[i] += c[i] * xs[i]


#: Rounding to 8 decimals moves a value of magnitude < 1e6 by at most 5e-9 (+ a few ulp): a value farther than
#: this from both bounds compares the same rounded or not.
_ROUND_MARGIN = 1e-7


@numba.njit(cache=True, inline="always")
def _within(x, lo, hi, absolute) -> bool:
    """All of round(x, 8) (absolute: |round(x, 8)|) strictly inside (lo, hi), as ``comfort`` tests them; the
    rounding is skipped for values clearly inside (same answer)."""
    for i in range(x.shape[0]):
        v = abs(x[i]) if absolute else x[i]
        if v > lo + _ROUND_MARGIN and v < hi - _ROUND_MARGIN and abs(v) < 1e6:
            continue
        v = np.round(x[i], 8)
        if absolute:
            v = abs(v)
        if not (v > lo and v < hi):
            return False
    return True


@numba.njit(cache=True)
def _comfortable(seq, with_history, lon_f, lat_f, smooth, deriv, yaw_acc, yaw_rate, lon_is_smooth, tmp) -> float:
    """v1.1 C (``with_history`` False) or HEAD HC of one (n, 11) state sequence (``comfort.comfort_v1`` /
    ``history_comfort``); the filters are :func:`comfort.savgol_bands` (lon / lat accelerations, the smoothing
    before the jerk derivative, that derivative, yaw acceleration, yaw rate). ``lon_is_smooth``: ``lon_f`` is
    ``smooth`` (HEAD's filters), so the smoothed lon acceleration of the lon-jerk check is the lon check's, reused.
    ``tmp``: (7, >= n) scratch."""
    n = seq.shape[0]
    ax, ay, mag, h = tmp[0, :n], tmp[1, :n], tmp[2, :n], tmp[3, :n]
    a, b, lon = tmp[4, :n], tmp[5, :n], tmp[6, :n]
    for i in range(n):
        if with_history:
            ax[i] = seq[i, AX] + ego_geometry.REAR_AXLE_TO_CENTER * seq[i, YAW_RATE] ** 2 \
                + ego_geometry.REAR_AXLE_TO_CENTER * seq[i, YAW_ACCEL]
        else:
            ax[i] = seq[i, AX]
        ay[i] = seq[i, AY]
        mag[i] = _hypot(seq[i, AX], seq[i, AY])
    # nuPlan phase_unwrap
    jumps = 0.0
    h[0] = seq[0, HEADING]
    for i in range(1, n):
        jumps += np.rint((seq[i, HEADING] - seq[i - 1, HEADING]) / (2 * np.pi))
        h[i] = seq[i, HEADING] - 2 * np.pi * jumps
    inf = np.inf
    _apply(lon_f, ax, lon)
    if not _within(lon, comfort.MIN_LON_ACCEL, comfort.MAX_LON_ACCEL, False):
        return 0.0
    _apply(lat_f, ay, a)
    if not _within(a, -inf, comfort.MAX_ABS_LAT_ACCEL, True):
        return 0.0
    _apply(smooth, mag, a)
    _apply(deriv, a, b)
    if not _within(b, -inf, comfort.MAX_ABS_MAG_JERK, True):
        return 0.0
    if lon_is_smooth:
        _apply(deriv, lon, b)
    else:
        _apply(smooth, ax, a)
        _apply(deriv, a, b)
    if not _within(b, -inf, comfort.MAX_ABS_LON_JERK, True):
        return 0.0
    _apply(yaw_acc, h, a)
    if not _within(a, -inf, comfort.MAX_ABS_YAW_ACCEL, True):
        return 0.0
    _apply(yaw_rate, h, a)
    if not _within(a, -inf, comfort.MAX_ABS_YAW_RATE, True):
        return 0.0
    return 1.0


@numba.njit(cache=True, inline="always")
def _orient(ax, ay, bx, by, cx, cy) -> float:
    return np.sign((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))


@numba.njit(cache=True, inline="always")
def _on_segment(ax, ay, bx, by, cx, cy) -> bool:
    return min(ax, bx) <= cx <= max(ax, bx) and min(ay, by) <= cy <= max(ay, by)


@numba.njit(cache=True)
def _ring_meets_box(box, j, red) -> bool:
    """``metrics.geometry.polygon_intersects_boxes`` for red ring j and one box (4, 2): a corner strictly in
    the ring, a ring vertex in the closed box, or a ring edge meeting a box edge."""
    (edges, edge_start, band_start, band_edge, origin, cell, nx, ny, cell_start, pair_poly, pair_inside,
     bbox) = red[0]
    pts, ring_start = red[1], red[2]
    for p in range(4):
        if _pip(box[p, 0], box[p, 1], j, edges, edge_start, band_start, band_edge, origin, cell, ny):
            return True
    lo, hi = ring_start[j], ring_start[j + 1]
    for v in range(lo, hi):
        pos, neg = True, True
        for p in range(4):
            q = (p + 1) % 4
            cr = (box[q, 0] - box[p, 0]) * (pts[v, 1] - box[p, 1]) - (box[q, 1] - box[p, 1]) * (pts[v, 0] - box[p, 0])
            pos = pos and cr >= 0
            neg = neg and cr <= 0
        if pos or neg:
            return True
    for v in range(lo, hi):
        w = v + 1 if v + 1 < hi else lo
        p1x, p1y, p2x, p2y = pts[v, 0], pts[v, 1], pts[w, 0], pts[w, 1]
        for p in range(4):
            q = (p + 1) % 4
            q1x, q1y, q2x, q2y = box[p, 0], box[p, 1], box[q, 0], box[q, 1]
            d1, d2 = _orient(q1x, q1y, q2x, q2y, p1x, p1y), _orient(q1x, q1y, q2x, q2y, p2x, p2y)
            d3, d4 = _orient(p1x, p1y, p2x, p2y, q1x, q1y), _orient(p1x, p1y, p2x, p2y, q2x, q2y)
            if d1 * d2 < 0 and d3 * d4 < 0:
                return True
            if ((d1 == 0 and _on_segment(q1x, q1y, q2x, q2y, p1x, p1y))
                    or (d2 == 0 and _on_segment(q1x, q1y, q2x, q2y, p2x, p2y))
                    or (d3 == 0 and _on_segment(p1x, p1y, p2x, p2y, q1x, q1y))
                    or (d4 == 0 and _on_segment(p1x, p1y, p2x, p2y, q2x, q2y))):
                return True
    return False


@numba.njit(cache=True)
def _center_steps(coords, oncoming, r, dist):
    """Distances (T,) the box centre of rollout r moves into each step (0 at step 0), for :func:`_ddc`: computed
    only at the ``oncoming`` steps, the only ones :func:`_ddc` counts (0 elsewhere)."""
    dist[0] = 0.0
    for t in range(1, coords.shape[1]):
        if not oncoming[r, t]:
            dist[t] = 0.0
            continue
        dist[t] = math.hypot(coords[r, t, _CENTER, 0] - coords[r, t - 1, _CENTER, 0],
                             coords[r, t, _CENTER, 1] - coords[r, t - 1, _CENTER, 1])


@numba.njit(cache=True)
def _ddc(dist, oncoming, center_int, r, head, horizon, comply, violate, step, csum) -> float:
    """``area.driving_direction_compliance`` of rollout r, given its :func:`_center_steps` ``dist``."""
    t_n = dist.shape[0]
    csum[0] = 0.0
    for t in range(t_n):
        keep = oncoming[r, t] and not center_int[r, t] if head else oncoming[r, t]
        step[t] = dist[t] if keep else 0.0
        csum[t + 1] = csum[t] + step[t]
    worst = -np.inf
    for t in range(t_n):
        worst = max(worst, csum[t + 1] - csum[max(t - horizon, 0)])
    if worst < comply:
        return 1.0
    return 0.5 if worst < violate else 0.0


@numba.njit(cache=True)
def _rollout_raw(ref, velocity, dpsi, cos_ref, sin_ref, start, use_history, args, states, raw):
    """Curvature fit and LQR rollouts of (K, 41, 3) reference poses (their headings' cosines / sines (K, 40))
    into ``states`` (K, 41, 11), then every raw metric of ``metrics.evaluate.raw_metrics`` into ``raw``
    (RAW, K); ``args`` = :func:`kernel_args`."""
    (drivable, lanes, lane_on_route, intersections, centerline, obs2, obs1, red, history, bands_c, bands_hc,
     fconst, iconst, offsets) = args
    stopped_nc, behind, static_score, stopped_ttc, ahead, dt, comply, violate = (
        fconst[0], fconst[1], fconst[2], fconst[3], fconst[4], fconst[5], fconst[6], fconst[7])
    horizon, lk_steps, last_v2, last_v1 = iconst[0], iconst[1], iconst[2], iconst[3]
    k, t_n = ref.shape[0], ref.shape[1]
    curvature = _curvature_fit(velocity, dpsi)
    cos_psi, sin_psi = np.empty((k, t_n)), np.empty((k, t_n))
    _track_trig(ref, velocity, curvature, start, cos_ref, sin_ref, states, cos_psi, sin_psi)
    poses = np.empty((k * t_n, 3))
    for r in range(k):
        for t in range(t_n):
            for c in range(3):
                poses[r * t_n + t, c] = states[r, t, c]
    coords = ego_geometry._ego_coords_trig(poses, cos_psi.reshape(k * t_n), sin_psi.reshape(k * t_n)).reshape(
        k, t_n, 5, 2)
    # map flags (area.ego_areas)
    corners = np.empty((k * t_n * 4, 2))
    center = np.empty((k * t_n, 2))
    rear = np.empty((k * t_n, 2))
    for r in range(k):
        for t in range(t_n):
            q = r * t_n + t
            for p in range(4):
                corners[4 * q + p, 0], corners[4 * q + p, 1] = coords[r, t, p, 0], coords[r, t, p, 1]
            center[q, 0], center[q, 1] = coords[r, t, _CENTER, 0], coords[r, t, _CENTER, 1]
            rear[q, 0], rear[q, 1] = states[r, t, 0], states[r, t, 1]
    d = drivable
    in_drivable = _any_kernel(corners, d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7], d[8], d[9], d[10], d[11], d[12])
    ln = lanes
    in_route = _any_of_kernel(center, ln[0], ln[1], ln[2], ln[3], ln[4], ln[5], ln[6], ln[7], ln[8], ln[9], ln[10],
                              ln[11], lane_on_route)
    it = intersections
    center_int = _any_kernel(center, it[0], it[1], it[2], it[3], it[4], it[5], it[6], it[7], it[8], it[9], it[10],
                             it[11], it[12]).reshape(k, t_n)
    rear_int = _any_kernel(rear, it[0], it[1], it[2], it[3], it[4], it[5], it[6], it[7], it[8], it[9], it[10], it[11],
                           it[12]).reshape(k, t_n)
    non_drivable = np.empty((k, t_n), dtype=np.bool_)
    oncoming = np.empty((k, t_n), dtype=np.bool_)
    for r in range(k):
        for t in range(t_n):
            q = r * t_n + t
            all_in = in_drivable[4 * q] and in_drivable[4 * q + 1] and in_drivable[4 * q + 2] and in_drivable[4 * q + 3]
            non_drivable[r, t] = not all_in
            oncoming[r, t] = not in_route[q]
    memo = np.full((k, t_n), -1, dtype=np.int8)
    ego_speed = np.empty((k, t_n))
    for r in range(k):
        for t in range(t_n):
            ego_speed[r, t] = _hypot(states[r, t, 3], states[r, t, 4])
    # NC / TTC, HEAD then v1.1 observation (shared lazily evaluated multiple-lanes flags)
    for obs, nc_row, ttc_row, last in ((obs2, NC, TTC, last_v2), (obs1, NC_V1, TTC_V1, last_v1)):
        corners_o, cent, present, radius, is_agent, speed, alo, ahi, win, win_chunk, nc_chunk, n_obj = obs
        if n_obj == 0:
            raw[nc_row, :] = 1.0
            raw[ttc_row, :] = 1.0
            continue
        raw[nc_row, :] = nc_kernel(states, coords, non_drivable, memo, lanes, corners_o, cent, present, radius, is_agent,
                                   speed, alo, ahi, nc_chunk, stopped_nc, behind, static_score,
                                   ego_geometry.CIRCUMRADIUS)
        raw[ttc_row, :] = ttc_kernel(states, ego_speed, cos_psi, sin_psi, coords, non_drivable, rear_int, memo, lanes,
                                     corners_o, cent, present, radius, alo, ahi, win, win_chunk, last, offsets, dt,
                                     stopped_ttc, ahead, behind, ego_geometry.CIRCUMRADIUS)
    # DAC, DDC, LK, progress, TLC, comfort per rollout
    step = np.empty(t_n)
    csum = np.empty(t_n + 1)
    dist = np.empty(t_n)
    ring_meta = red[3], red[4], red[5]
    bbox_r, active, n_rings = ring_meta
    box = np.empty((4, 2))
    pl = centerline
    ends = np.empty((2, 2))
    n_hist = history.shape[0]
    seq = np.empty((n_hist + t_n, NUM_STATE))
    for i in range(n_hist):
        for c in range(NUM_STATE):
            seq[i, c] = history[i, c]
    tmp = np.empty((7, n_hist + t_n))
    for r in range(k):
        ok = True
        for t in range(t_n):
            ok = ok and not non_drivable[r, t]
        raw[DAC, r] = 1.0 if ok else 0.0
        _center_steps(coords, oncoming, r, dist)
        raw[DDC, r] = _ddc(dist, oncoming, center_int, r, True, horizon, comply, violate, step, csum)
        raw[DDC_V1, r] = _ddc(dist, oncoming, center_int, r, False, horizon, comply, violate, step, csum)
        # LK: 0 after lk_steps consecutive counted steps beyond the centerline threshold (a step's distance is
        # only computed when it counts: outside intersections, until LK is 0)
        run, lk = 0, 1.0
        for t in range(t_n):
            if center_int[r, t]:
                continue
            if _beyond_point(coords[r, t, _CENTER, 0], coords[r, t, _CENTER, 1], pl[0], pl[2], pl[3], pl[4], pl[5],
                             pl[6], pl[7], pl[8]):
                run += 1
                if run >= lk_steps:
                    lk = 0.0
                    break
            else:
                run = 0
        raw[LK, r] = lk
        ends[0, 0], ends[0, 1] = coords[r, 0, _CENTER, 0], coords[r, 0, _CENTER, 1]
        ends[1, 0], ends[1, 1] = coords[r, t_n - 1, _CENTER, 0], coords[r, t_n - 1, _CENTER, 1]
        proj = _project_kernel(ends, pl[0], pl[1])
        raw[PROGRESS, r] = max(0.0, proj[1] - proj[0])
        tlc = 1.0
        for j in range(n_rings):
            for t in range(t_n):
                if not active[j, t]:
                    continue
                x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
                for p in range(4):
                    x0, y0 = min(x0, coords[r, t, p, 0]), min(y0, coords[r, t, p, 1])
                    x1, y1 = max(x1, coords[r, t, p, 0]), max(y1, coords[r, t, p, 1])
                if x0 <= bbox_r[j, 2] and x1 >= bbox_r[j, 0] and y0 <= bbox_r[j, 3] and y1 >= bbox_r[j, 1]:
                    for p in range(4):
                        box[p, 0], box[p, 1] = coords[r, t, p, 0], coords[r, t, p, 1]
                    if _ring_meets_box(box, j, red):
                        tlc = 0.0
                        break
            if tlc == 0.0:
                break
        raw[TLC, r] = tlc
        raw[C, r] = _comfortable(states[r], False, bands_c[0], bands_c[0], bands_c[1], bands_c[2], bands_c[3],
                                 bands_c[4], False, tmp)
        if use_history:
            for i in range(t_n):
                for c in range(NUM_STATE):
                    seq[n_hist + i, c] = states[r, i, c]
            raw[HC, r] = _comfortable(seq, True, bands_hc[0], bands_hc[0], bands_hc[0], bands_hc[1], bands_hc[2],
                                      bands_hc[3], True, tmp)
        else:
            raw[HC, r] = 1.0


@numba.njit(cache=True)
def _columns_kernel(raw, ec, ref, ref_v1, human, use_human, weights, threshold, out):
    """``api._columns`` into ``out`` (18, K): raw (RAW, K), ec (K,), the HEAD / v1.1 references' raw values
    (RAW,), the human's (RAW + 1,: its EC last); weights = ep, ttc, c, lk, hc, ec."""
    w_ep, w_ttc, w_c, w_lk, w_hc, w_ec = weights[0], weights[1], weights[2], weights[3], weights[4], weights[5]
    ref_mult = ref[NC] * ref[DAC] * ref[DDC] * ref[TLC]
    ref_z = ref[PROGRESS] * ref_mult
    ref_z_v1 = ref_v1[PROGRESS] * (ref_v1[NC_V1] * ref_v1[DAC])
    w_pdms = w_ep + w_ttc + w_c
    k = raw.shape[1]
    for r in range(k):
        nc, dac, ddc, tlc, ttc = raw[NC, r], raw[DAC, r], raw[DDC, r], raw[TLC, r], raw[TTC, r]
        lk, hc, progress, c = raw[LK, r], raw[HC, r], raw[PROGRESS, r], raw[C, r]
        nc_v1, ddc_v1, ttc_v1 = raw[NC_V1, r], raw[DDC_V1, r], raw[TTC_V1, r]
        z = max(progress * (nc * dac * ddc * tlc), ref_z)
        ep = 1.0
        if z > threshold:
            ep = min(max(progress / z, 0.0), 1.0)
        mult_v1 = nc_v1 * dac
        masked = progress * mult_v1
        z = max(masked, ref_z_v1)
        if z > threshold:
            ep_v1 = masked / z
        else:
            ep_v1 = 0.0 if mult_v1 == 0 else 1.0
        pdms = nc_v1 * dac * (w_ep * ep_v1 + w_ttc * ttc_v1 + w_c * c) / w_pdms
        e = ec[r]
        if use_human:
            nc = 1.0 if human[NC] == 0.0 and not np.isnan(nc) else nc
            dac = 1.0 if human[DAC] == 0.0 and not np.isnan(dac) else dac
            ddc = 1.0 if human[DDC] == 0.0 and not np.isnan(ddc) else ddc
            tlc = 1.0 if human[TLC] == 0.0 and not np.isnan(tlc) else tlc
            ttc = 1.0 if human[TTC] == 0.0 and not np.isnan(ttc) else ttc
            lk = 1.0 if human[LK] == 0.0 and not np.isnan(lk) else lk
            hc = 1.0 if human[HC] == 0.0 and not np.isnan(hc) else hc
            e = 1.0 if human[_EC] == 0.0 and not np.isnan(e) else e
        weighted = w_ep * ep + w_ttc * ttc + w_lk * lk + w_hc * hc
        total = w_ep + w_ttc + w_lk + w_hc
        if not np.isnan(e):
            weighted = weighted + w_ec * e
            total = total + w_ec
        epdms = nc * dac * ddc * tlc * weighted / total
        out[0, r], out[1, r], out[2, r], out[3, r], out[4, r], out[5, r] = nc, dac, ddc, tlc, ep, ttc
        out[6, r], out[7, r], out[8, r], out[9, r], out[10, r], out[11, r] = c, hc, lk, e, pdms, epdms
        out[12, r], out[13, r], out[14, r], out[15, r] = nc_v1, raw[DAC, r], ddc_v1, ep_v1
        out[16, r], out[17, r] = ttc_v1, c


@numba.njit(cache=True)
def _score_kernel(ref, velocity, dpsi, cos_ref, sin_ref, start, use_history, args, states, raw, ec, refs, use_human,
                  weights, threshold, out):
    """:func:`_rollout_raw` then :func:`_columns_kernel` in one compiled call; ``refs`` (3, RAW + 1) = the HEAD
    reference's, the v1.1 reference's and the human's :func:`raw_vector`. ``use_history`` is an argument, not a
    literal, so that this call shares :func:`_rollout_raw`'s one specialisation (a literal True compiles a second)."""
    _rollout_raw(ref, velocity, dpsi, cos_ref, sin_ref, start, use_history, args, states, raw)
    _columns_kernel(raw, ec, refs[0], refs[1], refs[2], use_human, weights, threshold, out)


@numba.njit(cache=True)
def row_flags(candidates: np.ndarray, max_abs: float) -> tuple[np.ndarray, np.ndarray]:
    """(K,) all values finite, (K,) some |x| or |y| > max_abs, of (K, 8, 3) candidates (one pass)."""
    k = candidates.shape[0]
    finite, absurd = np.ones(k, dtype=np.bool_), np.zeros(k, dtype=np.bool_)
    for r in range(k):
        for i in range(candidates.shape[1]):
            for c in range(candidates.shape[2]):
                v = candidates[r, i, c]
                if not np.isfinite(v):
                    finite[r] = False
                elif c < 2 and abs(v) > max_abs:
                    absurd[r] = True
    return finite, absurd


@numba.njit(cache=True)
def _checked_prepare(poses, start, max_abs):
    """:func:`row_flags` and :func:`_prepare` of (K, 8, 3) poses in one compiled call (the rows are independent:
    a valid row's outputs are those of preparing the valid rows alone)."""
    finite, absurd = row_flags(poses, max_abs)
    ref, proj, dpsi, cos_ref, sin_ref = _prepare(poses, start)
    return finite, absurd, ref, proj, dpsi, cos_ref, sin_ref


# ---------------------------------------------------------------------------------------------- entry points
def checked_prepare(poses: np.ndarray, start: np.ndarray, max_abs: float) -> tuple:
    """(finite (K,), absurd (K,), reference (K, 41, 3), fit inputs (proj, dpsi, cos, sin)) of (K, 8, 3) poses:
    :func:`row_flags` and the reference poses / fit inputs of :func:`raw_of_poses` in one call."""
    finite, absurd, ref, *fit_inputs = _checked_prepare(np.ascontiguousarray(poses, dtype=np.float64), start, max_abs)
    return finite, absurd, ref, fit_inputs


def score_prepared(ctx: SceneContext, reference: np.ndarray, fit_inputs: tuple, config: ScorerConfig,
                   refs: np.ndarray, use_human: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(states, raw, columns (18, K)) of prepared candidates (:func:`checked_prepare`), EC NaN: the same as
    :func:`rollout_raw` then :func:`columns` (``refs`` = :func:`raw_vector` of the HEAD reference, the v1.1
    reference and the human; the human row is ignored unless ``use_human``), in one compiled call."""
    proj, dpsi, cos_ref, sin_ref = fit_inputs
    velocity = proj @ _velocity_fit_operator(reference.shape[1] - 1).T
    k = len(reference)
    states = np.empty((k, reference.shape[1], NUM_STATE))
    raw = np.empty((len(RAW), k))
    out = np.empty((len(COLUMNS), k))
    weights, threshold = _column_constants(config)
    _score_kernel(reference, velocity, dpsi, cos_ref, sin_ref, ctx.start, True, kernel_args(ctx, config), states, raw,
                  np.full(k, np.nan), refs, use_human, weights, threshold, out)
    return states, raw, out


def rollout_raw(ctx: SceneContext, reference: np.ndarray, fit_inputs: tuple, config: ScorerConfig,
                use_history: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(states (K, 41, 11), raw (RAW, K)) of (K, 41, 3) reference poses with their :func:`_fit_inputs`
    (proj, dpsi, cos, sin): the velocity fit in numpy, then :func:`_rollout_raw`."""
    proj, dpsi, cos_ref, sin_ref = fit_inputs
    velocity = proj @ _velocity_fit_operator(reference.shape[1] - 1).T
    k = len(reference)
    states = np.empty((k, reference.shape[1], NUM_STATE))
    raw = np.empty((len(RAW), k))
    _rollout_raw(reference, velocity, dpsi, cos_ref, sin_ref, ctx.start, use_history, kernel_args(ctx, config), states,
                 raw)
    return states, raw


def reference_poses(poses: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(K, 41, 3) reference poses at 0.1 s of (K, 8, 3) poses at 0.5 s from the start state (11,) (its pose):
    ``simulation.interpolate_poses``, bit for bit, compiled (:func:`_prepare`)."""
    return _prepare(np.ascontiguousarray(poses, dtype=np.float64), start)[0]


def raw_of_poses(ctx: SceneContext, poses: np.ndarray, config: ScorerConfig, use_history: bool = True):
    """(states, raw) of (K, 8, 3) candidate poses (see :func:`rollout_raw`)."""
    reference, *fit_inputs = _prepare(np.ascontiguousarray(poses, dtype=np.float64), ctx.start)
    return rollout_raw(ctx, reference, fit_inputs, config, use_history)


def raw_of_references(ctx: SceneContext, reference: np.ndarray, config: ScorerConfig, use_history: bool = True):
    """(states, raw) of (K, 41, 3) reference poses at 0.1 s (PDM-Closed proposals, baselines)."""
    reference = np.ascontiguousarray(reference, dtype=np.float64)
    return rollout_raw(ctx, reference, _fit_inputs(reference), config, use_history)


def raw_dict(raw: np.ndarray, ec: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The raw table as ``metrics.evaluate.raw_metrics``'s dict (EC NaN unless given)."""
    out = {name: raw[i] for i, name in enumerate(RAW)}
    out["ec"] = np.full(raw.shape[1], np.nan) if ec is None else ec
    return out


def raw_vector(metrics: dict[str, float]) -> np.ndarray:
    """(RAW + 1,) raw values of one baseline rollout (its EC last) from a ``{metric: value}`` dict."""
    return np.array([metrics[name] for name in RAW] + [metrics.get("ec", np.nan)], dtype=np.float64)


def columns(raw: np.ndarray, ec: np.ndarray, ref: np.ndarray, ref_v1: np.ndarray, human: np.ndarray | None,
            config: ScorerConfig) -> np.ndarray:
    """(18, K) score columns (``COLUMNS``) from the candidates' raw table and the references' / human's
    :func:`raw_vector`."""
    out = np.empty((len(COLUMNS), raw.shape[1]))
    weights, threshold = _column_constants(config)
    _columns_kernel(raw, ec, ref, ref_v1, ref if human is None else human, human is not None, weights, threshold, out)
    return out


@functools.lru_cache(maxsize=64)
def _column_constants(config: ScorerConfig) -> tuple[np.ndarray, float]:
    """(weights ep, ttc, c, lk, hc, ec (6,), EP distance threshold) of :func:`_columns_kernel`; read-only."""
    weights = np.array([config.weight_ep, config.weight_ttc, config.weight_c, config.weight_lk, config.weight_hc,
                        config.weight_ec])
    weights.flags.writeable = False
    return weights, float(config.progress_distance_threshold)
