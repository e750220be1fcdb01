"""Per-scene structures the scorer precomputes once (map indices, observations, centerline, history)."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba
import numpy as np
import shapely
from shapely.geometry import Polygon

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scene.datatypes import DRIVABLE_LAYERS, EGO_HISTORY_TIMES, MapLayer, Scene
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.map_index import PolygonIndex, PolylineIndex
from fte_pipeline.scoring.observation import STEPS_V1, STEPS_V2, Observation, build_forecast, build_observation
from fte_pipeline.scoring.simulation import AX, AY, HEADING, NUM_STATE, VX, VY, X, Y, _interp, _unwrap_correction, _wrap, initial_state
from fte_pipeline.scene.datatypes import TRAFFIC_LIGHT_TIMES


class ScoringInputError(ValueError):
    """A scene cannot be scored (missing drivable area, route/centerline, ...); names the scene token."""

    def __init__(self, token: str, what: str):
        super().__init__(f"scene {token}: {what}")
        self.token = token
        self.what = what


@dataclass
class RedLights:
    """Red lane-connector polygons on the route: ``rings[j]`` (n, 2), ``active`` (J, 41) per 0.1 s step."""

    rings: list[np.ndarray]
    indices: list[PolygonIndex]
    bbox: np.ndarray
    active: np.ndarray


@dataclass
class SceneContext:
    """Everything per scene that does not depend on the candidates (ego t0 frame).

    Attributes:
        start: (11,) initial ego state.
        drivable: index of ROADBLOCK / INTERSECTION / CARPARK_AREA / DRIVABLE_AREA polygons.
        lanes: index of LANE and LANE_CONNECTOR polygons; ``lane_on_route`` (L,) bool per lane polygon.
        intersections: index of INTERSECTION polygons.
        centerline: route centerline with 0.5 m lane-keeping threshold.
        obs_v1 / obs_v2: 5 s raw observation (v1.1) and 4 s LogReplay observation (HEAD).
        red_lights: HEAD traffic-light polygons.
        forecast / forecast_heading: PDM-Closed's constant-velocity forecast of the t0 objects (51 steps)
            and their (N,) t0 headings (``observation.build_forecast``).
        history: (14, 11) interpolated past ego states at -1.5 .. -0.2 s (HEAD history comfort).
        speed_limit: m/s of the starting lane (PDM-Closed's IDM target), NaN when the map has none.
    """

    token: str
    start: np.ndarray
    drivable: PolygonIndex
    lanes: PolygonIndex
    lane_on_route: np.ndarray
    intersections: PolygonIndex
    centerline: PolylineIndex
    obs_v1: Observation
    obs_v2: Observation
    red_lights: RedLights
    history: np.ndarray
    forecast: Observation
    forecast_heading: np.ndarray
    speed_limit: float = float("nan")


def _area_rings(scene: Scene, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """The rings of the area polygons ``indices`` (distinct) for :meth:`PolygonIndex.from_rings`: each polygon's shell,
    then its holes in map order, rings under 3 points dropped: (pts (V, 2), starts (R,), sizes (R,), owners (R,)
    positions in ``indices``, P)."""
    m = scene.map
    shells, holes = m.area_polygons, m.area_holes
    pts = np.concatenate([np.asarray(shells.values, dtype=np.float64).reshape(-1, 2),
                          np.asarray(holes.values, dtype=np.float64).reshape(-1, 2)])
    starts, sizes, owners = _ring_selection(np.asarray(shells.offsets, dtype=np.int64),
                                            np.asarray(holes.offsets, dtype=np.int64),
                                            np.asarray(m.area_hole_owner, dtype=np.int64),
                                            np.asarray(indices, dtype=np.int64))
    return pts, starts, sizes, owners, len(indices)


@numba.njit(cache=True)
def _ring_selection(shell_offsets, hole_offsets, hole_owner, indices):
    """(starts, sizes, owners) of :func:`_area_rings`' rings (starts index its ``pts``: the hole points after all shell
    points), grouped by owner by a counting sort: each polygon's shell, then its holes in map order."""
    n_poly = indices.shape[0]
    position = np.full(shell_offsets.shape[0] - 1, -1, np.int64)
    for q in range(n_poly):
        position[indices[q]] = q
    shift = shell_offsets[-1]
    n_holes = hole_owner.shape[0]
    slot = np.zeros(n_poly + 1, np.int64)  # rings per polygon, then offsets
    for q in range(n_poly):
        slot[q + 1] += shell_offsets[indices[q] + 1] - shell_offsets[indices[q]] >= 3
    for h in range(n_holes):
        q = position[hole_owner[h]]
        if q >= 0 and hole_offsets[h + 1] - hole_offsets[h] >= 3:
            slot[q + 1] += 1
    for q in range(n_poly):
        slot[q + 1] += slot[q]
    starts = np.empty(slot[n_poly], np.int64)
    sizes = np.empty(slot[n_poly], np.int64)
    owners = np.empty(slot[n_poly], np.int64)
    for q in range(n_poly):
        a = indices[q]
        if shell_offsets[a + 1] - shell_offsets[a] >= 3:
            j = slot[q]
            starts[j], sizes[j], owners[j] = shell_offsets[a], shell_offsets[a + 1] - shell_offsets[a], q
            slot[q] += 1
    for h in range(n_holes):
        q = position[hole_owner[h]]
        if q >= 0 and hole_offsets[h + 1] - hole_offsets[h] >= 3:
            j = slot[q]
            starts[j], sizes[j], owners[j] = hole_offsets[h] + shift, hole_offsets[h + 1] - hole_offsets[h], q
            slot[q] += 1
    return starts, sizes, owners


@functools.lru_cache(maxsize=8)
def _history_times(dt: float) -> np.ndarray:
    """arange(-1.5, 0, dt) minus the last element (s, on a microsecond grid); read-only."""
    t_us = np.round(EGO_HISTORY_TIMES * 1e6).astype(np.int64)
    times = np.arange(t_us[0], t_us[-1], int(round(dt * 1e6)))[:-1] / 1e6
    times.flags.writeable = False
    return times


@numba.njit(cache=True)
def _history_kernel(times, knots, poses, velocities, accelerations):
    """(n, 11) states at ``times`` (n,) interpolated from the (4,) history knots: poses (4, 3) (heading unwrapped
    as ``numpy.unwrap`` does, the result wrapped), velocities and accelerations (4, 2); zeros elsewhere."""
    m = knots.shape[0]
    heading = np.empty(m)
    heading[0] = poses[0, 2]
    acc = 0.0
    for i in range(1, m):  # numpy.unwrap (period 2 pi, discontinuity pi), operation by operation
        acc += _unwrap_correction(poses[i, 2] - poses[i - 1, 2])
        heading[i] = poses[i, 2] + acc
    out = np.zeros((times.shape[0], NUM_STATE))
    for i in range(times.shape[0]):
        t = times[i]
        out[i, X], out[i, Y] = _interp(t, knots, poses[:, 0]), _interp(t, knots, poses[:, 1])
        out[i, HEADING] = _wrap(_interp(t, knots, heading))
        out[i, VX], out[i, VY] = _interp(t, knots, velocities[:, 0]), _interp(t, knots, velocities[:, 1])
        out[i, AX], out[i, AY] = _interp(t, knots, accelerations[:, 0]), _interp(t, knots, accelerations[:, 1])
    return out


def history_states(scene: Scene, dt: float = 0.1) -> np.ndarray:
    """(n, 11) past ego states at arange(-1.5, 0, dt) minus the last element (NAVSIM HC history): the logged
    history linearly interpolated (``numpy.interp`` / ``numpy.unwrap`` bit for bit, compiled)."""
    ego = scene.ego
    if not len(ego.history_poses) == len(ego.history_velocities) == len(ego.history_accelerations) \
            == len(EGO_HISTORY_TIMES):
        raise ValueError(f"ego history must have {len(EGO_HISTORY_TIMES)} rows (one per EGO_HISTORY_TIMES)")
    return _history_kernel(_history_times(float(dt)), EGO_HISTORY_TIMES,
                           np.ascontiguousarray(ego.history_poses, dtype=np.float64),
                           np.ascontiguousarray(ego.history_velocities, dtype=np.float64),
                           np.ascontiguousarray(ego.history_accelerations, dtype=np.float64))


def _red_lights(scene: Scene, num_steps: int) -> RedLights:
    m, tl = scene.map, scene.traffic_lights
    lane_of = m.lane_index()
    on_route = {str(x) for x in scene.route.lane_ids}
    frame = np.minimum(np.arange(num_steps) // 5, len(TRAFFIC_LIGHT_TIMES) - 1)
    rings, actives = [], []
    for j, lane_id in enumerate(np.asarray(tl.lane_ids).astype(str)):
        i = lane_of.get(lane_id)
        if i is None or lane_id not in on_route:
            continue
        ring = np.asarray(m.lane_polygons[i], dtype=np.float64)
        active = np.asarray(tl.is_red[j], dtype=bool)[frame]
        if len(ring) < 3 or not active.any():
            continue
        rings.append(ring)
        actives.append(active)
    bbox = np.array([[*r.min(axis=0), *r.max(axis=0)] for r in rings]).reshape(-1, 4)
    return RedLights(
        rings=rings,
        indices=[PolygonIndex.build([[r]], cell=0.5) for r in rings],
        bbox=bbox,
        active=np.array(actives, dtype=bool).reshape(-1, num_steps),
    )


def route_lane_set(scene: Scene) -> set[str]:
    """Route lane ids closed under same-direction left/right neighbours (NAVSIM's route roadblocks hold
    every lane of the roadblock, not only the followed one)."""
    m = scene.map
    index = m.lane_index()
    todo = [index[str(x)] for x in scene.route.lane_ids if str(x) in index]
    seen = set(todo)
    while todo:
        i = todo.pop()
        for j in (int(m.lane_left_neighbors[i]), int(m.lane_right_neighbors[i])):
            if j >= 0 and j not in seen:
                seen.add(j)
                todo.append(j)
    return {str(x) for x in scene.route.lane_ids} | {str(m.lane_ids[i]) for i in seen}


def starting_lane_speed_limit(scene: Scene, on_route: set[str] | None = None) -> float:
    """Speed limit (m/s, NaN if unknown) of PDM's starting lane: the on-route lane under the rear axle with the
    least heading error at its nearest centerline vertex, else the on-route lane nearest to the rear axle
    (``on_route``: the scene's :func:`route_lane_set`, computed when None)."""
    m = scene.map
    limits = np.asarray(m.lane_speed_limits, dtype=np.float64)
    on_route = route_lane_set(scene) if on_route is None else on_route
    lanes = [i for i, lane_id in enumerate(m.lane_ids) if str(lane_id) in on_route]
    if not lanes or not np.isfinite(limits[lanes]).any():
        return float("nan")
    under, errors, dists = [], [], []
    for i in lanes:
        line = np.asarray(m.lane_centerlines[i], dtype=np.float64)
        if len(line) < 2:
            continue
        d = np.hypot(line[:, 0], line[:, 1])
        k = int(np.argmin(d))
        seg = line[min(k, len(line) - 2) + 1] - line[min(k, len(line) - 2)]
        dists.append((float(d[k]), i))
        ring = np.asarray(m.lane_polygons[i], dtype=np.float64)
        if len(ring) >= 3 and shapely.intersects_xy(Polygon(ring), 0.0, 0.0):
            under.append(i)
            errors.append(abs(float(wrap_angle(np.arctan2(seg[1], seg[0])))))
    if under:
        return float(limits[under[int(np.argmin(errors))]])
    return float(limits[min(dists)[1]]) if dists else float("nan")


#: Map-index grid window (ego t0 frame, :func:`grid_window`): a trajectory braking or accelerating at up to
#: GRID_ACCEL over 4 s from the t0 speed, or GRID_LOG_FACTOR x the logged future's reach if farther, plus
#: GRID_MARGIN (box corners and slack), ahead and to both sides, at most GRID_MAX; GRID_BEHIND behind the ego.
GRID_ACCEL = 4.0  # m/s^2
GRID_LOG_FACTOR = 1.5
GRID_MARGIN = 15.0  # m
GRID_MAX = 120.0  # m
GRID_BEHIND = 20.0  # m


def grid_window(scene: Scene, start: np.ndarray) -> np.ndarray:
    """(xmin, ymin, xmax, ymax), m, ego t0 frame: where the map indices rasterise their grid. Where candidates can
    reach; a query outside takes the indices' exact fallback (slower, the same answer), so this sets speed only."""
    horizon = 4.0
    speed = float(np.hypot(start[VX], start[VY]))
    future = np.asarray(scene.ego.future_poses, dtype=np.float64)[:, :2]
    logged = float(np.abs(future[np.isfinite(future).all(axis=1)]).max(initial=0.0))
    reach = max(speed * horizon + 0.5 * GRID_ACCEL * horizon**2, GRID_LOG_FACTOR * logged) + GRID_MARGIN
    reach = min(reach, GRID_MAX) if np.isfinite(reach) else GRID_MAX
    return np.array([-min(GRID_BEHIND, reach), -reach, reach, reach])


def build_context(scene: Scene, config: ScorerConfig) -> SceneContext:
    """Validates the scene's map/route and precomputes the per-scene scorer structures."""
    m = scene.map
    layers = np.asarray(m.area_layers)
    drivable = np.diff(m.area_polygons.offsets) >= 3
    drivable &= np.logical_or.reduce([layers == int(layer) for layer in DRIVABLE_LAYERS])
    if not drivable.any():
        raise ScoringInputError(
            scene.token, "map has no drivable-area polygon (ROADBLOCK/INTERSECTION/CARPARK/DRIVABLE)"
        )
    centerline = np.asarray(scene.route.centerline, dtype=np.float64).reshape(-1, 3)
    if len(centerline) < 2 or not np.isfinite(centerline).all():
        raise ScoringInputError(scene.token, "route has no centerline (need >= 2 finite points)")
    lane_ends = m.lane_polygons.offsets[: m.num_lanes + 1]
    lane_keep = np.flatnonzero(np.diff(lane_ends) >= 3)  # lane rings are read in place: no per-lane arrays
    on_route = route_lane_set(scene)
    lane_ids = m.lane_ids.tolist()
    lane_on_route = np.array([str(lane_ids[i]) in on_route for i in lane_keep.tolist()], dtype=bool)
    cell = config.map_cell_size
    forecast, forecast_heading = build_forecast(scene, STEPS_V1)
    start = initial_state(scene)
    window = grid_window(scene, start)
    return SceneContext(
        token=scene.token,
        start=start,
        drivable=PolygonIndex.from_rings(*_area_rings(scene, np.flatnonzero(drivable)), cell=cell, window=window),
        lanes=PolygonIndex.from_rings(m.lane_polygons.values, lane_ends[lane_keep], np.diff(lane_ends)[lane_keep],
                                      np.arange(len(lane_keep)), len(lane_keep), cell=cell, window=window),
        lane_on_route=lane_on_route,
        intersections=PolygonIndex.from_rings(*_area_rings(scene, np.flatnonzero(layers == int(MapLayer.INTERSECTION))),
                                              cell=cell, window=window),
        centerline=PolylineIndex.build(centerline[:, :2], config.lane_keeping_deviation),
        obs_v1=build_observation(scene, STEPS_V1, log_replay=False),
        obs_v2=build_observation(scene, STEPS_V2, log_replay=True),
        red_lights=_red_lights(scene, STEPS_V2),
        history=history_states(scene, config.dt),
        forecast=forecast,
        forecast_heading=forecast_heading,
        speed_limit=starting_lane_speed_limit(scene, on_route),
    )
