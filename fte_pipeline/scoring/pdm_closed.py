"""PDM-Closed reference planner (NAVSIM metric caching) for EP normalisation, one per NAVSIM version.

Follows NAVSIM's ``PDMClosedPlanner`` (``PDMGenerator``, ``BatchIDMPolicy``, ``PDMObservation``; the
generator is identical in v1.1 and HEAD): 15 proposals = 3 paths (the route centerline, then shifted by
``pdm_lateral_offsets``) x 5 IDM policies (``pdm_speed_fractions`` x the starting lane's speed limit,
``SceneContext.speed_limit`` from the map's ``lane_speed_limits``; NAVSIM's fallback 15 m/s where unknown). Per path, from the exact projection of the rear axle onto it, IDM is
unrolled in 0.1 s Euler steps behind the lead object, which is searched every second step (NAVSIM's
``leading_agent_update_rate`` 2; step 1 reuses the zero-initialised lead record, a NAVSIM quirk that
brakes the first step) among the objects of the constant-velocity forecast (``observation.build_forecast``)
and the red route lanes at t0 that intersect the path corridor (path from the start progress to
+ max target speed x 5 s, buffered by half the ego width with square caps) and lie ahead: gap = polygon
distance from the ego box, lead speed = |v| projected on the ego heading. All paths and policies are
stepped together in one compiled call (:func:`_steps`; one call per step, numpy's pow between, where
numpy's pow is not libm's). The corridor test is decided by the objects' distance to the corridor's centre
line where that is conclusive (:func:`_corridor_classes`) and by GEOS on the buffered corridor in the band
around its edge; projections onto the path (:func:`line_locate`) and the per-step search (path pose, ego box,
GEOS polygon distance, nearest object, :func:`_lead_search`) are compiled operation by operation as GEOS and
numpy compute them, so the reference is bit-identical to the shapely loop they replaced. Proposals are
LQR-simulated and scored on the forecast with the version's own rules: v1.1 NC*DAC*(5 EP + 5 TTC + 2 C)/12
(DDC weight 0), HEAD NC*DAC*DDC*TLC*(5 EP + 5 TTC + 2 LK + 2 HC)/14 (no history: HC 1), EP normalised over
the 15 proposals. The reference is the best proposal's (unsimulated) path poses, first pose = the projected
start, as NAVSIM's metric cache stores it; the scorer simulates it like a candidate.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numba
import numpy as np
import shapely
import shapely.ops

from fte_pipeline.scoring import aggregate, ego_geometry, fused
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import RedLights, SceneContext
from fte_pipeline.scoring.simulation import DT, NUM_STEPS, VX, _interp, _unwrap_correction, _wrap

IDM_EXPONENT = 10.0
LEAD_UPDATE_STEPS = 2  # NAVSIM leading_agent_update_rate
TRAJECTORY_STEPS = 50  # PDM-Closed trajectory sampling (5 s): sets the corridor length
EGO_LENGTH = 2.0 * ego_geometry.HALF_LENGTH
VERSIONS = ("v1", "head")


@dataclasses.dataclass
class _Path:
    """One proposal path: vertices (C, 2), unwrapped vertex headings (C,), arc length (C,)."""

    points: np.ndarray
    heading: np.ndarray
    progress: np.ndarray

    @functools.cached_property
    def line(self) -> shapely.LineString:
        """The path as a shapely line, built on first use (only an exact corridor substring needs it)."""
        return shapely.linestrings(self.points)

    @property
    def length(self) -> float:
        return float(self.progress[-1])

    def corridor_coords(self, start: float, length: float) -> tuple[np.ndarray, shapely.LineString | None]:
        """The corridor's centre line: vertices with progress in [start, start + length] (NAVSIM's ``substring``
        fast path: (coords (n, 2), None), the line built only when needed) else the exact substring (its
        coordinates, the line)."""
        lo, hi = min(max(start, 0.0), self.length), min(max(start + length, 0.0), self.length)
        i0, i1 = np.searchsorted(self.progress, lo, "left"), np.searchsorted(self.progress, hi, "right")
        if i1 - i0 > 1:  # progress is sorted: the vertices within [lo, hi] are points[i0:i1]
            return self.points[i0:i1], None
        line = shapely.ops.substring(self.line, lo, hi)
        return shapely.get_coordinates(line), line

    def corridor(self, start: float, length: float) -> shapely.Polygon:
        """The driving corridor: :meth:`corridor_coords`' line buffered by half the ego width with square caps."""
        coords, line = self.corridor_coords(start, length)
        line = shapely.linestrings(coords) if line is None else line
        return line.buffer(ego_geometry.HALF_WIDTH, cap_style="square")


def proposal_paths(ctx: SceneContext, config: ScorerConfig) -> list[_Path]:
    """The route centerline shifted by each lateral offset (NAVSIM ``parallel_discrete_path``: along each
    vertex's normal, heading kept); vertex headings are the centerline's segment directions."""
    base = ctx.centerline.points
    d = np.diff(base, axis=0)
    seg_h = np.arctan2(d[:, 1], d[:, 0])  # trigonometry in numpy (its vectorised functions may differ from libm)
    points, heading, progress = _path_arrays(base, seg_h, np.sin(seg_h), np.cos(seg_h),
                                             np.asarray(config.pdm_lateral_offsets, dtype=np.float64))
    return [_Path(pts, heading, prog) for pts, prog in zip(points, progress)]


@numba.njit(cache=True)
def _path_arrays(base, seg_h, sin_h, cos_h, lateral):
    """:func:`proposal_paths`' points (P, C, 2), unwrapped headings (C,) and arc lengths (P, C) of the centerline
    base (C, 2) with segment headings seg_h (C - 1,) and their sines / cosines (the last one's again at the last
    vertex), shifted by the lateral offsets (P,), m, as numpy computes them (``numpy.unwrap``, cumulative sum)."""
    n_c, n_p = base.shape[0], lateral.shape[0]
    heading = np.empty(n_c)
    heading[0] = seg_h[0]
    acc = 0.0
    for c in range(1, n_c):
        h = seg_h[min(c, n_c - 2)]
        acc += _unwrap_correction(h - seg_h[c - 1])
        heading[c] = h + acc
    points = np.empty((n_p, n_c, 2))
    progress = np.empty((n_p, n_c))
    for p in range(n_p):
        run = 0.0
        for c in range(n_c):
            k = min(c, n_c - 2)
            points[p, c, 0] = base[c, 0] + lateral[p] * -sin_h[k]
            points[p, c, 1] = base[c, 1] + lateral[p] * cos_h[k]
            if c > 0:
                run += math.hypot(points[p, c, 0] - points[p, c - 1, 0], points[p, c, 1] - points[p, c - 1, 1])
            progress[p, c] = run
    return points, heading, progress


#: Steps at which the lead object is searched (NAVSIM updates it every second step; step 1 keeps the zeros).
UPDATE_STEPS = np.arange(LEAD_UPDATE_STEPS, NUM_STEPS + 1, LEAD_UPDATE_STEPS)


def _objects(ctx: SceneContext) -> tuple:
    """Lead candidates at the UPDATE_STEPS, the forecast objects (N) then the red lights (J): their rings as
    arrays, vertices (U, V, 2) (each ring unclosed, back to back) with offsets (N + J + 1,), their bounding
    boxes over all update steps (N + J, 4), the red lights' shapely polygons (J,), centroids (U, N + J, 2), t0
    headings (N + J,) and speeds (N + J,) (0 for static objects and red lights). Red lanes the t0 ego box
    lies within are dropped (NAVSIM's collided red lights)."""
    obs, red = ctx.forecast, ctx.red_lights
    lights = [shapely.Polygon(r) for r, on in zip(red.rings, red.active[:, 0]) if on]
    if lights:
        ego0 = shapely.polygons(ego_geometry.ego_coords(np.zeros(3))[:4])
        lights = [p for p in lights if not ego0.within(p)]
    light_rings = [shapely.get_coordinates(p.exterior)[:-1] for p in lights]  # as GEOS holds them, unclosed
    arrays = _object_arrays(
        obs.corners, obs.centroids, obs.is_agent, obs.speed, ctx.forecast_heading, UPDATE_STEPS,
        np.concatenate(light_rings) if lights else np.empty((0, 2)),
        np.cumsum([len(r) for r in light_rings], dtype=np.int64),
        np.array([[p.centroid.x, p.centroid.y] for p in lights]).reshape(-1, 2),
        np.array([p.bounds for p in lights]).reshape(-1, 4))
    vertices, offsets, bounds, centroids, heading, speeds = arrays
    return vertices, offsets, bounds, np.array(lights, dtype=object), centroids, heading, speeds


@numba.njit(cache=True)
def _object_arrays(corners, centres, is_agent, speed, heading, steps, light_pts, light_ends, light_c, light_bounds):
    """:func:`_objects`' arrays (vertices, offsets, bounds, centroids, headings, speeds) of the forecast's boxes
    corners (N, S, 4, 2), centres (N, S, 2), is_agent, speed, heading (N,) at ``steps`` (U,) and of the red
    lights' unclosed rings light_pts (L, 2) (ring j ends at light_ends[j]), centroids (J, 2), bounds (J, 4).
    A box's bounds are the least / greatest of its corners over all steps (NaN if any is NaN, as numpy's)."""
    n, n_u, n_l = corners.shape[0], steps.shape[0], light_c.shape[0]
    vertices = np.empty((n_u, 4 * n + light_pts.shape[0], 2))
    centroids = np.empty((n_u, n + n_l, 2))
    offsets = np.empty(n + n_l + 1, np.int64)
    bounds = np.empty((n + n_l, 4))
    obj_heading = np.zeros(n + n_l)
    obj_speed = np.zeros(n + n_l)
    for k in range(n):
        offsets[k] = 4 * k
        obj_heading[k] = heading[k]
        obj_speed[k] = speed[k] if is_agent[k] else 0.0
        x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
        nan_x = nan_y = False
        for u in range(n_u):
            st = steps[u]
            centroids[u, k, 0], centroids[u, k, 1] = centres[k, st, 0], centres[k, st, 1]
            for c in range(4):
                x, y = corners[k, st, c, 0], corners[k, st, c, 1]
                vertices[u, 4 * k + c, 0], vertices[u, 4 * k + c, 1] = x, y
                nan_x |= x != x
                nan_y |= y != y
                x0, x1, y0, y1 = min(x0, x), max(x1, x), min(y0, y), max(y1, y)
        bounds[k, 0] = np.nan if nan_x else x0
        bounds[k, 1] = np.nan if nan_y else y0
        bounds[k, 2] = np.nan if nan_x else x1
        bounds[k, 3] = np.nan if nan_y else y1
    offsets[n] = 4 * n
    for j in range(n_l):
        offsets[n + j + 1] = 4 * n + light_ends[j]
        bounds[n + j] = light_bounds[j]
        for u in range(n_u):
            centroids[u, n + j] = light_c[j]
    for i in range(light_pts.shape[0]):
        for u in range(n_u):
            vertices[u, 4 * n + i] = light_pts[i]
    return vertices, offsets, bounds, centroids, obj_heading, obj_speed


@numba.njit(cache=True, inline="always")
def _point_to_segment(px, py, ax, ay, bx, by) -> float:
    """GEOS ``Distance::pointToSegment``, operation by operation."""
    if ax == bx and ay == by:
        return math.sqrt((px - ax) * (px - ax) + (py - ay) * (py - ay))
    len2 = (bx - ax) * (bx - ax) + (by - ay) * (by - ay)
    r = ((px - ax) * (bx - ax) + (py - ay) * (by - ay)) / len2
    if r <= 0.0:
        return math.sqrt((px - ax) * (px - ax) + (py - ay) * (py - ay))
    if r >= 1.0:
        return math.sqrt((px - bx) * (px - bx) + (py - by) * (py - by))
    s = ((ay - py) * (bx - ax) - (ax - px) * (by - ay)) / len2
    return abs(s) * math.sqrt(len2)


@numba.njit(cache=True, inline="always")
def _segment_to_segment(ax, ay, bx, by, cx, cy, dx, dy) -> float:
    """GEOS ``Distance::segmentToSegment`` (0 when the segments intersect)."""
    if ax == bx and ay == by:
        return _point_to_segment(ax, ay, cx, cy, dx, dy)
    if cx == dx and cy == dy:
        return _point_to_segment(dx, dy, ax, ay, bx, by)
    apart = (min(ax, bx) > max(cx, dx) or max(ax, bx) < min(cx, dx)
             or min(ay, by) > max(cy, dy) or max(ay, by) < min(cy, dy))
    if not apart:
        denom = (bx - ax) * (dy - cy) - (by - ay) * (dx - cx)
        if denom == 0:
            apart = True
        else:
            r_num = (ay - cy) * (dx - cx) - (ax - cx) * (dy - cy)
            s_num = (ay - cy) * (bx - ax) - (ax - cx) * (by - ay)
            s = s_num / denom
            r = r_num / denom
            apart = r < 0 or r > 1 or s < 0 or s > 1
    if apart:
        return min(_point_to_segment(ax, ay, cx, cy, dx, dy), min(_point_to_segment(bx, by, cx, cy, dx, dy),
                   min(_point_to_segment(cx, cy, ax, ay, bx, by), _point_to_segment(dx, dy, ax, ay, bx, by))))
    return 0.0


@numba.njit(cache=True, inline="always")
def _in_or_on_ring(px, py, ring, lo, hi) -> bool:
    """GEOS ``RayCrossingCounter``: the point is inside the closed ring ring[lo:hi] or on its boundary."""
    crossings = 0
    for i in range(lo, hi):
        j = i + 1 if i + 1 < hi else lo
        x1, y1, x2, y2 = ring[i, 0], ring[i, 1], ring[j, 0], ring[j, 1]
        if x1 < px and x2 < px:
            continue
        if px == x2 and py == y2:
            return True
        if y1 == py and y2 == py:
            if min(x1, x2) <= px <= max(x1, x2):
                return True
            continue
        if (y1 > py and y2 <= py) or (y2 > py and y1 <= py):
            cross = (x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)
            if cross == 0.0:
                return True
            orient = 1 if cross > 0 else -1
            if y2 < y1:
                orient = -orient
            if orient == 1:
                crossings += 1
    return crossings % 2 == 1


@numba.njit(cache=True)
def polygon_distance(a, a_lo, a_hi, b, b_lo, b_hi) -> float:
    """GEOS ``DistanceOp`` distance of the polygons with unclosed rings a[a_lo:a_hi], b[b_lo:b_hi]: 0 if the
    first vertex of either lies in or on the other, else the least segment-to-segment distance."""
    if _in_or_on_ring(a[a_lo, 0], a[a_lo, 1], b, b_lo, b_hi) or _in_or_on_ring(b[b_lo, 0], b[b_lo, 1], a, a_lo, a_hi):
        return 0.0
    best = np.inf
    for i in range(a_lo, a_hi):
        i2 = i + 1 if i + 1 < a_hi else a_lo
        for j in range(b_lo, b_hi):
            j2 = j + 1 if j + 1 < b_hi else b_lo
            d = _segment_to_segment(a[i, 0], a[i, 1], a[i2, 0], a[i2, 1], b[j, 0], b[j, 1], b[j2, 0], b[j2, 1])
            if d < best:
                best = d
    return best


#: Segments per chunk of :func:`_line_index` (a chunk's bounding box bounds the distance to its segments).
LOCATE_CHUNK = 16


@numba.njit(cache=True, error_model="numpy")
def _line_index(line):
    """Of the polyline ``line`` (C, 2): each segment's length and start measure as GEOS sums them ((C - 1,)
    each), and the bounding boxes (x0, y0, x1, y1) of its runs of LOCATE_CHUNK segments (K, 4)."""
    n_s = max(line.shape[0] - 1, 0)
    lens, starts = np.empty(n_s), np.empty(n_s)
    boxes = np.empty(((n_s + LOCATE_CHUNK - 1) // LOCATE_CHUNK, 4))
    start = 0.0
    for i in range(n_s):
        ax, ay, bx, by = line[i, 0], line[i, 1], line[i + 1, 0], line[i + 1, 1]
        lens[i] = math.sqrt((ax - bx) * (ax - bx) + (ay - by) * (ay - by))
        starts[i] = start
        start += lens[i]
        k = i // LOCATE_CHUNK
        if i % LOCATE_CHUNK == 0:
            boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3] = min(ax, bx), min(ay, by), max(ax, bx), max(ay, by)
        else:
            boxes[k, 0], boxes[k, 1] = min(boxes[k, 0], bx), min(boxes[k, 1], by)
            boxes[k, 2], boxes[k, 3] = max(boxes[k, 2], bx), max(boxes[k, 3], by)
    return lens, starts, boxes


@numba.njit(cache=True, error_model="numpy", inline="always")
def _locate(line, lens, starts, boxes, px, py) -> float:
    """GEOS ``LengthIndexOfPoint::indexOf`` of (px, py) on the polyline ``line`` (C, 2) with its
    :func:`_line_index` (see :func:`line_locate`); a chunk whose box lies over 1 um farther than the least
    distance so far is skipped (none of its segments could replace that segment)."""
    best, measure = np.finfo(np.float64).max, -1.0
    for k in range(boxes.shape[0]):
        dx = max(boxes[k, 0] - px, px - boxes[k, 2], 0.0)
        dy = max(boxes[k, 1] - py, py - boxes[k, 3], 0.0)
        if math.sqrt(dx * dx + dy * dy) > best + 1e-6:
            continue
        for i in range(k * LOCATE_CHUNK, min((k + 1) * LOCATE_CHUNK, lens.shape[0])):
            ax, ay, bx, by = line[i, 0], line[i, 1], line[i + 1, 0], line[i + 1, 1]
            d = _point_to_segment(px, py, ax, ay, bx, by)
            if px == ax and py == ay:
                f = 0.0
            elif px == bx and py == by:
                f = 1.0
            else:
                dx, dy = bx - ax, by - ay
                f = ((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy)
            start = starts[i]
            at = start if f <= 0.0 else (start + f * lens[i] if f <= 1.0 else start + lens[i])
            if d < best and at > -1.0:
                measure, best = at, d
    return measure


@numba.njit(cache=True, error_model="numpy")
def line_locate(line, points) -> np.ndarray:
    """(Q,) GEOS ``LengthIndexOfPoint::indexOf`` (shapely ``line_locate_point``) of points (Q, 2) on the polyline
    ``line`` (C, 2), operation by operation: the measure of the first segment at least distance."""
    lens, starts, boxes = _line_index(line)
    out = np.empty(points.shape[0])
    for q in range(points.shape[0]):
        out[q] = _locate(line, lens, starts, boxes, points[q, 0], points[q, 1])
    return out


@numba.njit(cache=True, error_model="numpy")
def _locate_hits(line, hits, centroids) -> np.ndarray:
    """(U, N) :func:`line_locate` of the centroids (U, N, 2) where ``hits`` (U, N), NaN elsewhere; an object's
    centroid equal to its previous hit's (static objects, red lights) reuses that measure."""
    n_u, n_o = hits.shape
    lens, starts, boxes = _line_index(line)
    out = np.full((n_u, n_o), np.nan)
    for o in range(n_o):
        last = -1
        for u in range(n_u):
            if not hits[u, o]:
                continue
            px, py = centroids[u, o, 0], centroids[u, o, 1]
            if last >= 0 and px == centroids[last, o, 0] and py == centroids[last, o, 1]:
                out[u, o] = out[last, o]
            else:
                out[u, o] = _locate(line, lens, starts, boxes, px, py)
            last = u
    return out


@numba.njit(cache=True, inline="always")
def _box_gap(x0, y0, x1, y1, ring, lo, hi) -> float:
    """Distance of the box [x0, x1] x [y0, y1] to the bounding box of ring[lo:hi]: at most the distance of any
    polygons within them."""
    rx0, ry0, rx1, ry1 = ring[lo, 0], ring[lo, 1], ring[lo, 0], ring[lo, 1]
    for i in range(lo + 1, hi):
        rx0, ry0 = min(rx0, ring[i, 0]), min(ry0, ring[i, 1])
        rx1, ry1 = max(rx1, ring[i, 0]), max(ry1, ring[i, 1])
    dx = max(rx0 - x1, x0 - rx1, 0.0)
    dy = max(ry0 - y1, y0 - ry1, 0.0)
    return math.sqrt(dx * dx + dy * dy)


@numba.njit(cache=True)
def _lead_search(s_prev, hits, obj_s, vertices, offsets, obj_heading, obj_speed, points, heading, progress, lead):
    """One lead update of ``_unroll`` for every policy p in place into ``lead`` (P, 3): among the objects in
    the corridor (``hits`` (M,)) ahead of s_prev[p] (``obj_s`` (M,)), the one nearest (GEOS polygon distance)
    to the ego box at its path pose; free driving (the path end, standing) when there is none."""
    length = progress[progress.shape[0] - 1]
    pose = np.empty((1, 3))
    for p in range(s_prev.shape[0]):
        lead[p, 0], lead[p, 1], lead[p, 2] = length, 0.0, EGO_LENGTH / 2
        prev = s_prev[p]
        ahead = False
        for m in range(hits.shape[0]):
            if hits[m] and obj_s[m] > prev:
                ahead = True
                break
        if not ahead:
            continue
        at = min(max(prev, 1e-5), length)
        pose[0, 0] = _interp(at, progress, points[:, 0])
        pose[0, 1] = _interp(at, progress, points[:, 1])
        pose[0, 2] = _wrap(_interp(at, progress, heading))
        box = ego_geometry._ego_coords(pose)[0]
        x0, y0, x1, y1 = box[:4, 0].min(), box[:4, 1].min(), box[:4, 0].max(), box[:4, 1].max()
        best, best_m = np.inf, -1
        for m in range(hits.shape[0]):
            if not hits[m]:
                continue
            gap = np.inf
            if obj_s[m] > prev:
                # an object whose bounding box lies over 1 um farther than the best gap cannot replace it
                if best_m >= 0 and _box_gap(x0, y0, x1, y1, vertices, offsets[m], offsets[m + 1]) > best + 1e-6:
                    continue
                gap = polygon_distance(box, 0, 4, vertices, offsets[m], offsets[m + 1])
            if best_m < 0 or gap < best:
                best, best_m = gap, m
        rel = _wrap(obj_heading[best_m] - pose[0, 2])
        lead[p, 0] = prev + best
        lead[p, 1] = obj_speed[best_m] * np.cos(rel)
        lead[p, 2] = 0.0


@numba.njit(cache=True)
def _path_poses(s, n_p, points, heading, progress) -> np.ndarray:
    """(R, T, 3) poses of the rows of arc lengths s (R, T) on their paths (row r on path r // n_p; path arrays
    (paths, C, ...)), clipped to [1e-5, length] (NAVSIM ``PDMPath.interpolate``) as numpy's clip, interp and
    angle wrap compute them (NaN stays NaN)."""
    out = np.empty((s.shape[0], s.shape[1], 3))
    for r in range(s.shape[0]):
        i = r // n_p
        length = progress[i, progress.shape[1] - 1]
        for t in range(s.shape[1]):
            at = s[r, t]
            if np.isnan(at):
                out[r, t, 0], out[r, t, 1], out[r, t, 2] = at, at, at
                continue
            at = min(max(at, 1e-5), length)
            out[r, t, 0] = _interp(at, progress[i], points[i, :, 0])
            out[r, t, 1] = _interp(at, progress[i], points[i, :, 1])
            out[r, t, 2] = _wrap(_interp(at, progress[i], heading[i]))
    return out


def _numpy_pow_is_libm() -> bool:
    """Whether numpy's float64 power loop on this host is its scalar baseline, which calls libm's ``pow`` as
    compiled code does; the AVX-512 (X86_V4) loop uses SVML's, which differs from libm's in the last bit for
    some inputs. False where numpy cannot say (numpy < 2.1)."""
    try:
        from numpy.lib.introspect import opt_func_info
    except ImportError:
        return False
    current = opt_func_info(func_name="^power$", signature="^float64")["power"]["ddd"]["current"]
    return current.startswith("baseline") and "X86_V4" not in current and "AVX512" not in current


#: numpy's ``x ** IDM_EXPONENT`` equals libm's pow bit for bit here, so ``_steps`` runs the whole unroll at once.
NUMPY_POW_IS_LIBM = _numpy_pow_is_libm()


@numba.njit(cache=True, error_model="numpy")
def _steps(t0, t1, own_pow, power, targets, s, v, lead, n_p, hits, obj_s, vertices, offsets, obj_heading, obj_speed,
           points, heading, progress, min_gap, headway, root, accel_max, decel_max):
    """The 0.1 s steps t0 .. t1 - 1 of every (path, policy) row of s, v (R = paths x n_p, 51): on update steps
    the lead search of each path's n_p rows (``_lead_search``; ``hits`` / ``obj_s`` (paths, U, M), path arrays
    (paths, C, ...)), then the IDM Euler step into s[:, t], v[:, t] (NAVSIM ``BatchIDMPolicy``) in numpy's
    operation order. ``power`` (R,) = (v / ``targets``) ** 10 is computed here with libm's pow when
    ``own_pow`` (only where it equals numpy's, :data:`NUMPY_POW_IS_LIBM`: the reference must stay
    bit-identical), else given by numpy for the one step t0 (t1 = t0 + 1)."""
    for t in range(t0, t1):
        if own_pow:
            for p in range(s.shape[0]):
                power[p] = (v[p, t - 1] / targets[p]) ** IDM_EXPONENT
        if t % LEAD_UPDATE_STEPS == 0:
            u = t // LEAD_UPDATE_STEPS - 1
            for i in range(points.shape[0]):
                rows = slice(i * n_p, (i + 1) * n_p)
                _lead_search(s[rows, t - 1], hits[i, u], obj_s[i, u], vertices[u], offsets, obj_heading, obj_speed,
                             points[i], heading[i], progress[i], lead[rows])
        for p in range(s.shape[0]):
            vp = v[p, t - 1]
            s_star = min_gap + vp * headway + vp * (vp - lead[p, 1]) / root
            s_alpha = max(lead[p, 0] - s[p, t - 1] - lead[p, 2], min_gap)
            ratio = s_star / s_alpha
            accel = accel_max * (1.0 - power[p] - ratio * ratio)
            accel = min(max(accel, -decel_max), accel_max)
            s[p, t] = s[p, t - 1] + DT * vp
            v[p, t] = vp + DT * accel


#: Corridor test margins (metres from the centre line) bounding GEOS's ``buffer(HALF_WIDTH = H, square caps,
#: quad_segs 8)`` of a line none of whose segments is shorter than CORRIDOR_MIN_SEGMENT (GEOS 3.14
#: ``OffsetCurveBuilder`` / ``OffsetSegmentGenerator``; the buffer keeps the areas of positive depth of the raw
#: offset curve, each curve point is within H of the line but for the deviations below). Inward: a round join's
#: fillet splits its angle a into round(a / (pi / 16)) chords (none below pi / 32), each under 1.5 x pi / 16 wide,
#: so inside the arc by under H (1 - cos(3 pi / 64)) = 0.01083 H; an outside turn whose offset ends are under
#: 1e-3 H apart keeps only the first; a point under 1e-4 H from the one before is dropped; square caps hold the
#: end discs: every point nearer than H (1 - 0.01083 - 0.0011) = 0.9880 H to the line is in the corridor.
#: Outward: offset points lie at H, fillet points on the H circle, inside-turn closing points between an offset
#: point and its vertex, the two skips above add at most 1.1e-3 H: no point of the corridor is farther than
#: 1.0011 H from the line unless within 1.1e-3 H of a cap (the rectangle reaching H beyond an end along its
#: segment, H to either side; :func:`_caps`), so within (sqrt 2 + 0.0011) H of that end. Each margin keeps over
#: 2.5e-3 H (2.9 mm) to spare for rounding; GEOS's snap-rounded retry after a failed exact noding is not covered.
#: tests/test_pdm_closed.py checks them against GEOS at the edges of random scorer-like corridors.
CORRIDOR_INNER = 0.985 * ego_geometry.HALF_WIDTH
CORRIDOR_OUTER_SIDE = 1.004 * ego_geometry.HALF_WIDTH
CORRIDOR_OUTER = (math.sqrt(2.0) + 0.004) * ego_geometry.HALF_WIDTH
CORRIDOR_CAP_GAP = 0.004 * ego_geometry.HALF_WIDTH
#: GEOS simplifies the buffer's input line first (``BufferInputLineSimplifier``, tolerance H / 100), deleting a
#: vertex only nearer than that to the vertex kept before it (its sampled check starts at that vertex): a line
#: with no segment shorter than twice that is buffered as given; other lines are left to GEOS.
CORRIDOR_MIN_SEGMENT = ego_geometry.HALF_WIDTH / 50


@numba.njit(cache=True)
def _caps(line) -> np.ndarray:
    """(8, 2) the square caps of ``line`` (C >= 2, 2) buffered by HALF_WIDTH, at its start then its end: the
    rectangles reaching HALF_WIDTH beyond each end along its segment, HALF_WIDTH to either side (unclosed rings)."""
    h, n_c = ego_geometry.HALF_WIDTH, line.shape[0]
    caps = np.empty((8, 2))
    for e in range(2):
        end, prev = (0, 1) if e == 0 else (n_c - 1, n_c - 2)
        dx, dy = line[end, 0] - line[prev, 0], line[end, 1] - line[prev, 1]
        norm = math.sqrt(dx * dx + dy * dy)
        dx, dy = h * dx / norm, h * dy / norm
        ex, ey = line[end, 0], line[end, 1]
        caps[4 * e] = ex - dy, ey + dx
        caps[4 * e + 1] = ex - dy + dx, ey + dx + dy
        caps[4 * e + 2] = ex + dy + dx, ey - dx + dy
        caps[4 * e + 3] = ex + dy, ey - dx
    return caps


@numba.njit(cache=True)
def _corridor_classes(line, vertices, offsets, bounds, inner, outer_side, outer, cap_gap, min_segment):
    """(U, N) int8 per update step and object (rings vertices[u, offsets[o]:offsets[o + 1]], bounds (N, 4) over
    all steps): 1 when the polygon lies nearer than ``inner`` to the polyline ``line`` (C, 2) (its first vertex
    inside the polygon, or an edge pair within ``inner``); 0 when its bounds are farther than ``outer`` from the
    line's bounding box, or it lies farther than ``outer`` from the line, or farther than ``outer_side`` from it
    and than ``cap_gap`` from both square caps (:func:`_caps`); else 2 (left to GEOS). All 2 when the line is
    closed (GEOS buffers it as a ring, without caps) or has a segment shorter than ``min_segment`` (metres; GEOS
    may simplify it)."""
    n_u, n_o, n_c = vertices.shape[0], bounds.shape[0], line.shape[0]
    out = np.zeros((n_u, n_o), np.int8)
    if n_c == 0:
        return out
    undecided = line[0, 0] == line[n_c - 1, 0] and line[0, 1] == line[n_c - 1, 1]
    for c in range(n_c - 1):
        dx, dy = line[c + 1, 0] - line[c, 0], line[c + 1, 1] - line[c, 1]
        undecided |= dx * dx + dy * dy < min_segment * min_segment
    if undecided:
        out[:] = 2
        return out
    lx0, ly0, lx1, ly1 = line[0, 0], line[0, 1], line[0, 0], line[0, 1]
    for c in range(1, n_c):
        lx0, ly0 = min(lx0, line[c, 0]), min(ly0, line[c, 1])
        lx1, ly1 = max(lx1, line[c, 0]), max(ly1, line[c, 1])
    lx0, ly0, lx1, ly1 = lx0 - outer, ly0 - outer, lx1 + outer, ly1 + outer
    caps = _caps(line)
    segs = np.empty(max(n_c - 1, 0), np.int64)
    for k in range(n_o):
        if not (bounds[k, 0] <= lx1 and bounds[k, 2] >= lx0 and bounds[k, 1] <= ly1 and bounds[k, 3] >= ly0):
            continue
        lo, hi = offsets[k], offsets[k + 1]
        # the segments within ``outer`` of the object's bounds over all steps: the per-step test below skips
        # every other one anyway (each step's ring lies within those bounds)
        n_s = 0
        for c in range(n_c - 1):
            ax, ay, bx, by = line[c, 0], line[c, 1], line[c + 1, 0], line[c + 1, 1]
            if not (min(ax, bx) - bounds[k, 2] > outer or bounds[k, 0] - max(ax, bx) > outer
                    or min(ay, by) - bounds[k, 3] > outer or bounds[k, 1] - max(ay, by) > outer):
                segs[n_s] = c
                n_s += 1
        if n_s == 0:  # farther than ``outer`` from the line at every step (its start point too): 0
            continue
        for u in range(n_u):
            ring = vertices[u]
            x0, y0 = ring[lo:hi, 0].min(), ring[lo:hi, 1].min()
            x1, y1 = ring[lo:hi, 0].max(), ring[lo:hi, 1].max()
            if _in_or_on_ring(line[0, 0], line[0, 1], ring, lo, hi):
                out[u, k] = 1
                continue
            best = np.inf
            for j in range(n_s):
                c = segs[j]
                ax, ay, bx, by = line[c, 0], line[c, 1], line[c + 1, 0], line[c + 1, 1]
                if (min(ax, bx) - x1 > outer or x0 - max(ax, bx) > outer or min(ay, by) - y1 > outer
                        or y0 - max(ay, by) > outer):
                    continue
                for i in range(lo, hi):
                    i2 = i + 1 if i + 1 < hi else lo
                    d = _segment_to_segment(ax, ay, bx, by, ring[i, 0], ring[i, 1], ring[i2, 0], ring[i2, 1])
                    best = min(best, d)
                if best < inner:
                    break
            if best < inner:
                out[u, k] = 1
            elif best > outer or (best > outer_side and polygon_distance(caps, 0, 4, ring, lo, hi) > cap_gap
                                  and polygon_distance(caps, 4, 8, ring, lo, hi) > cap_gap):
                out[u, k] = 0
            else:
                out[u, k] = 2
    return out


def _corridor_objects(path: _Path, start: float, length: float, objects: tuple) -> tuple:
    """(hits (U, M) bool, obj_s (U, M) progress along ``path``, NaN where no hit) of the lead candidates that
    intersect the corridor of ``path`` from ``start`` over ``length`` metres at each update step. Objects whose
    distance to the corridor's centre line decides the test (:func:`_corridor_classes`) skip GEOS; the rest
    become shapely polygons and are tested against the buffered corridor."""
    vertices, offsets, bounds, lights, centroids, _, _ = objects
    n_u, n_obj = len(vertices), len(offsets) - 1
    if not n_obj:
        return np.zeros((n_u, n_obj), dtype=bool), np.full((n_u, n_obj), np.nan)
    coords, line = path.corridor_coords(start, length)
    cls = _corridor_classes(coords, vertices, offsets, bounds, CORRIDOR_INNER, CORRIDOR_OUTER_SIDE, CORRIDOR_OUTER,
                            CORRIDOR_CAP_GAP, CORRIDOR_MIN_SEGMENT)
    hits = cls == 1
    ui, oi = np.nonzero(cls == 2)
    if len(ui):
        n_box = n_obj - len(lights)
        box = oi < n_box  # forecast boxes (4 vertices each); red lights keep their polygons
        rings = np.empty(len(ui), dtype=object)
        rings[box] = shapely.polygons(vertices[ui[box][:, None], offsets[oi[box]][:, None] + np.arange(4)])
        rings[~box] = lights[oi[~box] - n_box]
        line = shapely.linestrings(coords) if line is None else line
        corridor = line.buffer(ego_geometry.HALF_WIDTH, cap_style="square")
        shapely.prepare(corridor)
        hits[ui, oi] = shapely.intersects(corridor, rings)
    return hits, _locate_hits(path.points, hits, centroids)


def _unroll(paths: list[_Path], ctx: SceneContext, targets: np.ndarray, objects: tuple,
            config: ScorerConfig) -> np.ndarray:
    """(paths x P, 41, 3) path poses of P IDM policies (target speeds (P,)) on each path (NAVSIM
    ``PDMGenerator``), all paths stepped together."""
    vertices, offsets, _, _, _, obj_heading, obj_speed = objects
    n_p = len(targets)
    s = np.empty((len(paths) * n_p, NUM_STEPS + 1))
    v = np.empty((len(paths) * n_p, NUM_STEPS + 1))
    starts = np.array([line_locate(path.points, np.zeros((1, 2)))[0] for path in paths])
    s[:, 0] = np.repeat(starts, n_p)
    v[:, 0] = ctx.start[VX]
    length = abs(float(targets.max())) * TRAJECTORY_STEPS * DT
    hits, obj_s = map(np.stack, zip(*[_corridor_objects(path, float(start), length, objects)
                                      for path, start in zip(paths, starts)]))
    points, heading, progress = (np.stack([getattr(path, a) for path in paths]) for a in ("points", "heading", "progress"))
    lead = np.zeros((len(s), 3))  # progress, speed, rear length: zero until the first update (NAVSIM)
    root = 2.0 * np.sqrt(config.pdm_accel_max * config.pdm_decel_max)
    all_targets = np.tile(targets, len(paths))
    power = np.empty(len(s))
    args = (all_targets, s, v, lead, n_p, hits, obj_s, vertices, offsets, obj_heading, obj_speed, points, heading,
            progress, config.pdm_min_gap, config.pdm_headway, root, config.pdm_accel_max, config.pdm_decel_max)
    if NUMPY_POW_IS_LIBM:
        _steps(1, NUM_STEPS + 1, True, power, *args)
    else:
        for t in range(1, NUM_STEPS + 1):
            power[:] = (v[:, t - 1] / all_targets) ** IDM_EXPONENT  # numpy's pow (see _steps)
            _steps(t, t + 1, False, power, *args)
    return _path_poses(s, n_p, points, heading, progress)


def pdm_closed_proposals(ctx: SceneContext, config: ScorerConfig) -> np.ndarray:
    """(15, 41, 3) proposal path poses (path major in ``pdm_lateral_offsets`` order, speed fraction minor)."""
    limit = ctx.speed_limit if np.isfinite(ctx.speed_limit) else config.pdm_fallback_target_speed
    targets = limit * np.asarray(config.pdm_speed_fractions, dtype=np.float64)
    return _unroll(proposal_paths(ctx, config), ctx, targets, _objects(ctx), config)


def _forecast_context(ctx: SceneContext) -> SceneContext:
    """``ctx`` with the forecast as observation and the red lights held at their t0 state."""
    red = ctx.red_lights
    held = RedLights(red.rings, red.indices, red.bbox, np.repeat(red.active[:, :1], red.active.shape[1], axis=1))
    return dataclasses.replace(ctx, obs_v1=ctx.forecast, obs_v2=ctx.forecast, red_lights=held)


def _ep_multipliers(nc, dac, ddc, tlc, nc_v1) -> dict[str, np.ndarray]:
    """(P,) multipliers that mask each version's EP normaliser over P proposals: HEAD NC*DAC*DDC*TLC, v1.1 NC*DAC."""
    return {"head": nc * dac * ddc * tlc, "v1": nc_v1 * dac}


def proposal_scores(m: dict[str, np.ndarray], config: ScorerConfig, version: str) -> np.ndarray:
    """(P,) PDM-Closed's own score of P proposals from their forecast ``raw_metrics`` (with v1.1 columns),
    ``version`` "v1" or "head"."""
    mult = _ep_multipliers(m["nc"], m["dac"], m["ddc"], m["tlc"], m["nc_v1"])[version]
    if version == "v1":
        z = float(np.max(m["progress"] * mult))
        ep = aggregate.ego_progress_v1(m["progress"], mult, z, 1.0, config)
        return aggregate.pdms_v1(m["nc_v1"], m["dac"], ep, m["ttc_v1"], m["c"], config)
    cols = {k: m[k] for k in ("nc", "dac", "ddc", "tlc", "ttc", "lk", "hc")}
    cols["ep"] = aggregate.ego_progress_v2(m["progress"], mult, float(np.max(m["progress"] * mult)), 1.0, config)
    cols["ec"] = np.full(len(mult), np.nan)
    return aggregate.epdms(cols, config)


def _best_proposals(raw: np.ndarray, config: ScorerConfig) -> tuple[int, int]:
    """(v1, head) index of the best of P proposals by :func:`proposal_scores` from their raw table (RAW, P): in
    one :func:`fused.columns` call, EP's normaliser (the proposals' greatest masked progress, m) passed as a
    reference with that progress and multipliers 1, which computes the same operations; :func:`proposal_scores`
    itself where a normaliser is NaN (the compiled max would drop it, numpy's keeps it)."""
    mult = _ep_multipliers(raw[fused.NC], raw[fused.DAC], raw[fused.DDC], raw[fused.TLC], raw[fused.NC_V1])
    ref = np.ones((2, len(fused.RAW) + 1))
    ref[0, fused.PROGRESS] = np.max(raw[fused.PROGRESS] * mult["head"])
    ref[1, fused.PROGRESS] = np.max(raw[fused.PROGRESS] * mult["v1"])
    if np.isnan(ref[:, fused.PROGRESS]).any():
        m = fused.raw_dict(raw)
        return int(np.argmax(proposal_scores(m, config, "v1"))), int(np.argmax(proposal_scores(m, config, "head")))
    cols = fused.columns(raw, np.full(raw.shape[1], np.nan), ref[0], ref[1], None, config)
    return int(np.argmax(cols[fused.COLUMNS.index("pdms")])), int(np.argmax(cols[fused.COLUMNS.index("epdms")]))


def pdm_closed_paths(ctx: SceneContext, config: ScorerConfig) -> dict[str, np.ndarray]:
    """{"v1": (41, 3), "head": (41, 3)}: the EP reference poses of each NAVSIM version (best proposal's path)."""
    proposals = pdm_closed_proposals(ctx, config)
    raw = fused.raw_of_references(_forecast_context(ctx), proposals, config, use_history=False)[1]
    return {ver: proposals[i].copy() for ver, i in zip(VERSIONS, _best_proposals(raw, config))}


def pdm_closed_path(ctx: SceneContext, config: ScorerConfig, version: str = "head") -> np.ndarray:
    """(41, 3) EP reference poses of one NAVSIM version ("v1" or "head")."""
    return pdm_closed_paths(ctx, config)[version]
