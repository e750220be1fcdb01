"""ScenarioNet scenario descriptions (nuScenes, Waymo, nuPlan, AV2 ... conversions) -> :class:`Recording`.

ScenarioNet stores one scenario per pickle (``sd_<dataset>_<version>_<id>.pkl`` by default, any
name when listed in a dataset's ``dataset_mapping.pkl``)::

    {id, version, length, metadata{dataset, map, sample_rate, ts, sdc_id, ...},
     tracks{id: {type, state{position (T, 3), heading (T,), velocity (T, 2), length/width/height (T,) or (T, 1),
                             valid (T,)}, metadata}},
     map_features{id: {type, polyline, polygon?, width?, entry_lanes?, exit_lanes?, left/right_boundaries?, ...}},
     dynamic_map_states{id: {type: TRAFFIC_LIGHT, lane, state{object_state: [T]}}}}

in one frame for the whole scenario (global map coordinates for the nuScenes conversions used here;
newer ScenarioNet versions shift each scenario so that the ego starts at the origin, and such a
scenario gets neither raster nor camera, which need map coordinates). This
module reads it with the restricted unpickler and builds the log's :class:`Recording`:

* **Time**: ``metadata.sample_rate`` (seconds per step, else the spacing of ``metadata.ts``) is
  checked; anything but exactly 0.1 s (e.g. 20 Hz nuPlan) is resampled onto a 10 Hz grid by
  linear interpolation (headings along the shorter arc); a resampled step is valid only where
  the steps it interpolates are.
* **Ego** (the ``sdc_id`` track): ScenarioNet's nuScenes converter stores the ego ``length`` and
  ``width`` swapped (1.73 m x 4.08 m); a vehicle is never wider than long, so they are swapped
  back (Renault Zoe, 4.08 m x 1.73 m x 1.56 m). Position reference: the nuScenes ``ego_pose``
  (and its CAN-bus pose) is the midpoint of the rear axle, like AV2's ``city_SE3_egovehicle``, so
  those are used as is; Waymo and nuPlan store the box centre, which is moved back by
  ``EgoState.rear_axle_to_center`` (1.461 m, nuPlan's Pacifica; an approximation for Waymo).
  Ego velocities and accelerations are Savitzky-Golay derivatives of the rear-axle positions
  (:func:`fte_pipeline.sources.kinematics.ego_dynamics`), in the ego body frame of each step.
  The last few steps of a nuScenes scenario, where the converter switches from the CAN-bus ego pose
  to interpolated keyframe poses (a jump of 0.2-3 m), are cut (:func:`nuscenes_ego_end`).
* **Objects**: box centres with ``valid`` masks (invalid steps hold zeros); types mapped to NAVSIM
  classes (:data:`TRACK_TYPES`); size = first valid sighting; tracks never valid within the kept
  span are left out. nuScenes velocities are recomputed
  from positions (the converter fills forward differences and zeros at track ends); other datasets
  keep their measured velocities.
* **Map**: lanes (centerline; polygon if given, else built from ``width``, from the distance to the
  lane's ``left/right_boundaries`` features, or from the scenario's median lane width), lane mark types (from the lane's ``left/right_boundaries`` when given,
  otherwise by associating road lines lying along each lane edge; the converters' drivable-area
  outlines ``boundary_<k>`` count as ROAD_EDGE; unmatched: NONE inside intersections, else UNKNOWN), topology from
  ``entry_lanes`` / ``exit_lanes`` (or, when a conversion has none, from lane ends meeting lane
  starts), neighbours (given, or the parallel same-direction lane one lane width to the side),
  crosswalks, and the drivable area: the nuScenes drivable-area raster of the
  map location when available (:mod:`fte_pipeline.sources.nuscenes_raster`), else the union of
  the lane polygons, closed morphologically (``map_ops.union_rings`` with ``CRACK_CLOSING_RADIUS``) so that the
  seams between lane segments (polylines that do not quite touch, wedges outside angled joints) are not
  off-road; area ids ``drivable_area_<k>`` from the raster, ``lane_union_<k>`` otherwise
  (:func:`fte_pipeline.scene.provenance.drivable_provenance` reads them back per scene).
* **Traffic lights**: ``dynamic_map_states`` lane states; red = STOP / ARROW_STOP / RED.
* **Camera**: nuScenes CAM_FRONT frames from an mmdetection3d info file are attached at the step
  whose ego pose they match (:mod:`fte_pipeline.sources.nuscenes_camera`).
"""

from __future__ import annotations

import fnmatch
import posixpath
from collections import defaultdict
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any, Callable, Iterable

import numpy as np
from scipy.spatial import cKDTree

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scene.datatypes import AGENT_DT, EgoState, MapData, MapLayer
from fte_pipeline.scene.provenance import LANE_UNION_PREFIX, RASTER_PREFIX
from fte_pipeline.sources import nuscenes_camera, nuscenes_raster
from fte_pipeline.sources.base import Recording, SourceAdapter, SourceError
from fte_pipeline.sources.kinematics import ego_dynamics, masked_derivative
from fte_pipeline.sources.licenses import license_text
from fte_pipeline.sources.map_ops import CRACK_CLOSING_RADIUS, build_map, union_rings
from fte_pipeline.sources.safe_pickle import load_pickle, loads_pickle

if TYPE_CHECKING:
    from fte_pipeline.sources.store_mirror import Listing, SourceMirror

#: ScenarioNet (MetaDrive) object type -> NAVSIM object class.
TRACK_TYPES = {
    "VEHICLE": "vehicle",
    "PEDESTRIAN": "pedestrian",
    "CYCLIST": "bicycle",
    "TRAFFIC_CONE": "traffic_cone",
    "TRAFFIC_BARRIER": "barrier",
    "TRAFFIC_OBJECT": "generic_object",
    "OTHER": "generic_object",
    "UNSET": "generic_object",
}
#: ScenarioNet lane type -> MapData lane type.
LANE_TYPES = {
    "LANE_SURFACE_STREET": "VEHICLE",
    "LANE_SURFACE_UNSTRUCTURE": "VEHICLE",
    "LANE_FREEWAY": "VEHICLE",
    "LANE_BIKE_LANE": "BIKE",
    "LANE_UNKNOWN": "UNKNOWN",
}
#: ScenarioNet road line / edge type -> lane mark type (AV2 ``LaneMarkType`` names).
LINE_MARKS = {
    "ROAD_LINE_BROKEN_SINGLE_WHITE": "DASHED_WHITE",
    "ROAD_LINE_SOLID_SINGLE_WHITE": "SOLID_WHITE",
    "ROAD_LINE_SOLID_DOUBLE_WHITE": "DOUBLE_SOLID_WHITE",
    "ROAD_LINE_BROKEN_SINGLE_YELLOW": "DASHED_YELLOW",
    "ROAD_LINE_BROKEN_DOUBLE_YELLOW": "DOUBLE_DASH_YELLOW",
    "ROAD_LINE_SOLID_SINGLE_YELLOW": "SOLID_YELLOW",
    "ROAD_LINE_SOLID_DOUBLE_YELLOW": "DOUBLE_SOLID_YELLOW",
    "ROAD_LINE_PASSING_DOUBLE_YELLOW": "SOLID_DASH_YELLOW",
    "UNKNOWN_LINE": "UNKNOWN",
    "ROAD_EDGE_BOUNDARY": "ROAD_EDGE",
    "ROAD_EDGE_MEDIAN": "ROAD_EDGE",
    "ROAD_EDGE_SIDEWALK": "ROAD_EDGE",
}
#: ScenarioNet polygon feature type -> area layer.
AREA_LAYERS = {"CROSSWALK": MapLayer.CROSSWALK, "DRIVEWAY": MapLayer.CARPARK_AREA}
#: id prefix of the drivable-area outlines ScenarioNet's nuScenes / nuPlan converters store as solid white lines.
OUTLINE_PREFIX = "boundary_"
#: ScenarioNet's dataset index files: file name -> relative folder, and file name -> scenario metadata.
DATASET_MAPPING_FILE = "dataset_mapping.pkl"
DATASET_INDEX_FILES = frozenset({DATASET_MAPPING_FILE, "dataset_summary.pkl"})
#: traffic-light states that mean "stop".
RED_STATES = frozenset({"LANE_STATE_STOP", "LANE_STATE_ARROW_STOP", "TRAFFIC_LIGHT_RED"})
#: datasets whose ego position is the rear axle (others: box centre).
REAR_AXLE_EGO_DATASETS = frozenset({"nuscenes", "av2"})
#: datasets whose converter derives velocities from positions (recomputed here by central differences).
DERIVED_VELOCITY_DATASETS = frozenset({"nuscenes"})
#: the nuScenes ego (Renault Zoe): length, width, height in metres.
NUSCENES_EGO_SIZE = (4.08, 1.73, 1.56)

#: nuScenes ego tail check: the last this many steps are searched for a pose-source switch ...
NUSCENES_TAIL_STEPS = 10
#: ... detected as a second difference of the ego position above this (metres; 30 m/s^2 at 10 Hz).
NUSCENES_TAIL_JUMP = 0.3

DEFAULT_LANE_HALF_WIDTH = 1.75
#: a lane boundary farther than this from the centerline (metres) is not used for the lane's width.
MAX_HALF_WIDTH = 4.0
#: a lane edge sample belongs to a road line within this distance (metres).
MARK_MATCH_DISTANCE = 1.0
#: a lane side takes the majority line type if at least this fraction of its samples matched.
MARK_MIN_FRACTION = 0.5
#: lane end / start points closer than this (metres) are linked when no topology is given.
TOPOLOGY_LINK_DISTANCE = 0.5
TOPOLOGY_LINK_HEADING = np.pi / 4
#: a neighbour probe (one lane width to the side) must land this close to the neighbour's centerline (metres) ...
NEIGHBOR_MATCH_DISTANCE = 1.0
#: ... which must head the same way within this (radians).
NEIGHBOR_HEADING = np.pi / 9


def _err(path: Path, message: str, scene: str | None = None, field: str | None = None) -> SourceError:
    return SourceError(path, message, scene=scene, field=field)


# ----------------------------------------------------------------------------------------------- time


def _time_axis(data: dict, path: Path, scene: str, length: int) -> np.ndarray:
    """(T,) seconds of each step from ``metadata.ts`` / ``metadata.sample_rate``; checked to be increasing."""
    meta = data["metadata"]
    ts = meta.get("ts")
    rate = meta.get("sample_rate")
    if ts is not None:
        ts = np.asarray(ts, dtype=np.float64).reshape(-1)
        if len(ts) != length:
            raise _err(path, f"{len(ts)} timestamps for {length} steps", scene, "metadata.ts")
    elif rate is not None:
        ts = np.arange(length) * float(rate)
    else:
        raise _err(path, "neither metadata.ts nor metadata.sample_rate is given", scene, "metadata.sample_rate")
    if length > 1 and not np.all(np.diff(ts) > 0):
        raise _err(path, "timestamps are not strictly increasing", scene, "metadata.ts")
    if rate is not None and length > 1:
        spacing = float(np.median(np.diff(ts)))
        if abs(spacing - float(rate)) > 1e-3:
            raise _err(path, f"sample_rate {rate} s disagrees with the timestamp spacing {spacing:.4f} s", scene, "metadata.sample_rate")
    return ts


#: a time axis whose every stamp is within this of ``ts[0] + k * 0.1 s`` (step k) is taken as 10 Hz and snapped
#: (float32 timestamps, logging jitter; AV2 sweeps jitter by milliseconds too); seconds.
GRID_TOLERANCE_S = 5e-3


def _resample_plan(ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """For a non-10 Hz axis: (T',) new times, (T',) left source index, (T',) weight of the right one; None if already 10 Hz.

    The new axis runs from ``ts[0]`` in 0.1 s steps up to ``ts[-1]`` (a last stamp up to ``GRID_TOLERANCE_S`` early
    still counts, so that jitter never loses the last step).
    """
    if len(ts) < 2 or np.all(np.abs(ts - ts[0] - np.arange(len(ts)) * AGENT_DT) < GRID_TOLERANCE_S):
        return None
    steps = int(np.floor((ts[-1] - ts[0] + GRID_TOLERANCE_S) / AGENT_DT)) + 1
    new = ts[0] + np.arange(steps) * AGENT_DT
    left = np.clip(np.searchsorted(ts, new + 1e-9, side="right") - 1, 0, len(ts) - 2)
    w = np.clip((new - ts[left]) / (ts[left + 1] - ts[left]), 0.0, 1.0)
    w[np.abs(w) < 1e-6] = 0.0
    w[np.abs(w - 1.0) < 1e-6] = 1.0
    return new, left, w


def _interp(values: np.ndarray, left: np.ndarray, w: np.ndarray, angle: bool = False) -> np.ndarray:
    """Linear interpolation along axis 1 of (N, T, ...) ``values``; angles along the shorter arc."""
    a, b = values[:, left], values[:, left + 1]
    shape = (1, len(w)) + (1,) * (values.ndim - 2)
    wb = w.reshape(shape)
    if angle:
        return wrap_angle(a + wb * wrap_angle(b - a))
    return a + wb * (b - a)


def _interp_valid(valid: np.ndarray, left: np.ndarray, w: np.ndarray) -> np.ndarray:
    a, b = valid[:, left], valid[:, left + 1]
    return np.where(w == 0.0, a, np.where(w == 1.0, b, a & b))


# --------------------------------------------------------------------------------------------- tracks


def _column(state: dict, key: str, length: int, width: int | None, path: Path, scene: str, track: str) -> np.ndarray:
    value = state.get(key)
    if value is None:
        raise _err(path, f"track {track} has no state.{key}", scene, f"tracks.{track}.state.{key}")
    arr = np.asarray(value, dtype=np.float64)
    expected = length * (width or 1)
    if arr.size != expected:
        raise _err(path, f"track {track} state.{key} has shape {arr.shape}, expected {length} steps", scene, f"tracks.{track}.state.{key}")
    return arr.reshape((length, width) if width else (length,))


def _stack_tracks(tracks: dict, ids: list[str], length: int, path: Path, scene: str) -> dict[str, np.ndarray]:
    """Per-field (N, T, ...) arrays of the tracks ``ids`` (non-empty)."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("position", "heading", "velocity", "valid", "length", "width", "height")}
    for tid in ids:
        state = tracks[tid].get("state") if isinstance(tracks[tid], dict) else None
        if not isinstance(state, dict):
            raise _err(path, f"track {tid} has no state dict", scene, f"tracks.{tid}.state")
        position = np.asarray(state.get("position", np.zeros((0, 0))), dtype=np.float64)
        if position.ndim != 2 or position.shape[0] != length or position.shape[1] < 2:
            raise _err(path, f"track {tid} state.position has shape {position.shape}, expected ({length}, 2 or 3)", scene, f"tracks.{tid}.state.position")
        cols["position"].append(position[:, :2])
        cols["heading"].append(_column(state, "heading", length, None, path, scene, tid))
        cols["velocity"].append(_column(state, "velocity", length, 2, path, scene, tid))
        cols["valid"].append(_column(state, "valid", length, None, path, scene, tid) > 0.5)
        for key in ("length", "width", "height"):
            cols[key].append(_column(state, key, length, None, path, scene, tid))
    return {k: np.stack(v) for k, v in cols.items()}


def nuscenes_ego_end(position: np.ndarray) -> int:
    """Number of leading steps to keep of a nuScenes scenario with (T, 2) ego ``position``.

    ScenarioNet's nuScenes converter overwrites the ego with the 10 Hz CAN-bus pose where it exists;
    the CAN bus usually ends a few steps before the scene, and the remaining steps keep the
    interpolated keyframe ``ego_pose``, which sits 0.2-3 m away from the CAN-bus track. That jump
    (a second difference above ``NUSCENES_TAIL_JUMP`` within the last ``NUSCENES_TAIL_STEPS``) and
    everything after it is cut.
    """
    if len(position) < 3:
        return len(position)
    second = np.linalg.norm(position[2:] - 2.0 * position[1:-1] + position[:-2], axis=1)
    centre = np.arange(1, len(position) - 1)
    jumps = np.flatnonzero((second > NUSCENES_TAIL_JUMP) & (centre >= len(position) - NUSCENES_TAIL_STEPS))
    return int(centre[jumps[0]]) + 1 if len(jumps) else len(position)


def _first_valid(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N,) value of each row at its first valid step (0 for never-valid rows)."""
    first = np.argmax(valid, axis=1)
    out = values[np.arange(len(values)), first]
    return np.where(valid.any(axis=1), out, 0.0)


def _ego_arrays(arrays: dict[str, np.ndarray], dataset: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The ego (row 0 of the stacked tracks, valid at every step) on the recording grid.

    Returns:
        (T, 3) global rear-axle x, y, heading; (T, 2) velocity and (T, 2) acceleration in the body
        frame of each step (``kinematics.ego_dynamics``); (3,) length, width, height.
    """
    heading = wrap_angle(arrays["heading"][0])
    length, width, height = (float(arrays[k][0, 0]) for k in ("length", "width", "height"))
    if width > length:  # ScenarioNet's nuScenes ego box is stored width-first
        length, width = width, length
    position = arrays["position"][0]
    if dataset not in REAR_AXLE_EGO_DATASETS:  # box centre -> rear axle
        position = position - EgoState.rear_axle_to_center * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    poses = np.concatenate([position, heading[:, None]], axis=1)
    velocity, acceleration = ego_dynamics(poses, AGENT_DT)
    return poses, velocity, acceleration, np.array([length, width, height])


def _object_arrays(arrays: dict[str, np.ndarray], raw_types: list[str], dataset: str) -> dict[str, np.ndarray]:
    """The ``track_*`` fields of a Recording from rows 1: of the stacked tracks (invalid steps zero)."""
    valid = arrays["valid"][1:]
    types = np.empty(len(raw_types), dtype=object)
    types[:] = [TRACK_TYPES.get(t, "generic_object") for t in raw_types]
    sizes = np.stack([_first_valid(arrays[k][1:], valid) for k in ("length", "width", "height")], axis=1)
    poses = np.concatenate([arrays["position"][1:], np.where(valid, wrap_angle(arrays["heading"][1:]), 0.0)[..., None]], axis=2)
    if dataset in DERIVED_VELOCITY_DATASETS:
        velocities = masked_derivative(arrays["position"][1:], valid, AGENT_DT)
    else:
        velocities = arrays["velocity"][1:]
    return {
        "track_types": types, "track_sizes": sizes, "track_poses": poses, "track_velocities": velocities, "track_valid": valid,
    }


# ------------------------------------------------------------------------------------------------ map


def _as_points(value: Any) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 2 or len(arr) == 0:
        return None
    return arr[:, :2]


def _open_ring(ring: np.ndarray) -> np.ndarray:
    return ring[:-1] if len(ring) > 1 and np.allclose(ring[0], ring[-1]) else ring


def _normals(line: np.ndarray) -> np.ndarray:
    """(n, 2) unit left normals of an (n, 2) polyline."""
    if len(line) < 2:
        return np.tile([0.0, 1.0], (len(line), 1))
    tangent = np.gradient(line, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    tangent = np.divide(tangent, norm, out=np.tile([1.0, 0.0], (len(line), 1)), where=norm > 1e-9)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _ring_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _polyline_length(line: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum()) if len(line) > 1 else 0.0


def _feature_ids(value: Any) -> list[str]:
    """Lane ids from ScenarioNet link lists (plain ids, or dicts with ``feature_id``)."""
    if value is None:
        return []
    out = []
    for item in np.asarray(value, dtype=object).reshape(-1) if not isinstance(value, list) else value:
        out.append(str(item["feature_id"]) if isinstance(item, dict) else str(item))
    return out


def _boundary_mark(boundaries: Any, features: dict) -> str | None:
    """Mark type of the boundary covering most of a lane (Waymo-style ``left/right_boundaries``), or None.

    A boundary typed ``UNKNOWN_LINE`` (Waymo's TYPE_UNKNOWN, e.g. a curb) takes the type of the feature it
    names (``boundary_feature_id``): a ``ROAD_EDGE_*`` feature is a road edge. Still unknown: None, so that
    the geometric association decides.
    """
    if not boundaries:
        return None
    best, best_len = None, -1
    for b in boundaries:
        span = int(b.get("lane_end_index", 0)) - int(b.get("lane_start_index", 0))
        if span > best_len:
            best, best_len = b, span
    mark = LINE_MARKS.get(str(best.get("boundary_type", "UNKNOWN_LINE")), "UNKNOWN")
    if mark == "UNKNOWN":
        feature = features.get(str(best.get("boundary_feature_id")))
        mark = LINE_MARKS.get(str(feature.get("type")), "UNKNOWN") if isinstance(feature, dict) else "UNKNOWN"
    return None if mark == "UNKNOWN" else mark


def _densify(line: np.ndarray, step: float) -> np.ndarray:
    if len(line) < 2:
        return line
    seg = np.diff(line, axis=0)
    n = np.maximum(np.ceil(np.linalg.norm(seg, axis=1) / step).astype(int), 1)
    t = np.concatenate([np.arange(k) / k for k in n])
    start = np.repeat(line[:-1], n, axis=0)
    return np.concatenate([start + np.repeat(seg, n, axis=0) * t[:, None], line[-1:]], axis=0)


def _associate_marks(
    centerlines: list[np.ndarray], half_widths: np.ndarray, lines: list[tuple[np.ndarray, str]]
) -> tuple[list[str | None], list[str | None]]:
    """Left / right mark types of each lane from the road lines running along its edges.

    Every interior centerline point is offset by the lane's half width to both sides; a side takes
    the majority mark of the lines within ``MARK_MATCH_DISTANCE`` of its samples if at least
    ``MARK_MIN_FRACTION`` of them matched, else None.
    """
    num = len(centerlines)
    left_marks: list[str | None] = [None] * num
    right_marks: list[str | None] = [None] * num
    if not lines or num == 0:
        return left_marks, right_marks
    marks = sorted({m for _, m in lines})
    mark_code = {m: i for i, m in enumerate(marks)}
    pts, codes = [], []
    for line, mark in lines:
        dense = _densify(line, 0.5)
        pts.append(dense)
        codes.append(np.full(len(dense), mark_code[mark]))
    tree = cKDTree(np.concatenate(pts))
    point_codes = np.concatenate(codes)
    samples, owners = [], []
    for i, line in enumerate(centerlines):
        inner = line[1:-1] if len(line) > 2 else line
        normals = _normals(line)[1:-1] if len(line) > 2 else _normals(line)
        samples.append(np.concatenate([inner + normals * half_widths[i], inner - normals * half_widths[i]]))
        owners.append(np.concatenate([np.full(len(inner), 2 * i), np.full(len(inner), 2 * i + 1)]))
    samples_all, owner_all = np.concatenate(samples), np.concatenate(owners)
    dist, idx = tree.query(samples_all, distance_upper_bound=MARK_MATCH_DISTANCE)
    matched = np.isfinite(dist)
    total = np.bincount(owner_all, minlength=2 * num)
    votes = np.zeros((2 * num, len(marks)), dtype=np.int64)
    np.add.at(votes, (owner_all[matched], point_codes[idx[matched]]), 1)
    hits = votes.sum(axis=1)
    for side in np.flatnonzero((hits > 0) & (hits >= MARK_MIN_FRACTION * np.maximum(total, 1))):
        mark = marks[int(np.argmax(votes[side]))]
        (left_marks if side % 2 == 0 else right_marks)[side // 2] = mark
    return left_marks, right_marks


def _boundary_half_width(line: np.ndarray, boundaries: Any, features: dict, default: float) -> np.ndarray:
    """(n,) distance from each centerline point to the lane's boundary features on one side (metres).

    ``boundaries`` are Waymo-style ``{boundary_feature_id, ...}`` records; points farther than
    ``MAX_HALF_WIDTH`` from every boundary (or lanes without any) get ``default``.
    """
    rings = []
    for b in boundaries or []:
        feature = features.get(str(b.get("boundary_feature_id"))) if isinstance(b, dict) else None
        points = _as_points(feature.get("polyline")) if isinstance(feature, dict) else None
        if points is not None:
            rings.append(_densify(points, 0.5))
    if not rings:
        return np.full(len(line), default)
    dist, _ = cKDTree(np.concatenate(rings)).query(line, distance_upper_bound=MAX_HALF_WIDTH)
    return np.where(np.isfinite(dist) & (dist > 0.3), dist, default)


def _geometric_topology(centerlines: list[np.ndarray]) -> tuple[list[list[int]], list[list[int]]]:
    """Successors / predecessors of lanes whose end point meets another lane's start (same heading)."""
    num = len(centerlines)
    succ: list[list[int]] = [[] for _ in range(num)]
    pred: list[list[int]] = [[] for _ in range(num)]
    usable = [i for i, c in enumerate(centerlines) if len(c) >= 2]
    if len(usable) < 2:
        return succ, pred
    starts = np.array([centerlines[i][0] for i in usable])
    ends = np.array([centerlines[i][-1] for i in usable])
    start_dir = np.array([np.arctan2(*(centerlines[i][1] - centerlines[i][0])[::-1]) for i in usable])
    end_dir = np.array([np.arctan2(*(centerlines[i][-1] - centerlines[i][-2])[::-1]) for i in usable])
    tree = cKDTree(starts)
    for a, near in enumerate(tree.query_ball_point(ends, TOPOLOGY_LINK_DISTANCE)):
        for b in sorted(near):
            if a != b and abs(wrap_angle(start_dir[b] - end_dir[a])) < TOPOLOGY_LINK_HEADING:
                succ[usable[a]].append(usable[b])
                pred[usable[b]].append(usable[a])
    return succ, pred


def _geometric_neighbors(centerlines: list[np.ndarray], half_widths: np.ndarray, is_intersection: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M,) left and right same-direction neighbour lane index (-1 if none) of every lane.

    Used when a conversion gives no neighbours (nuScenes): from the middle of a lane's centerline,
    a probe one lane width (twice its half width) to each side must land within
    ``NEIGHBOR_MATCH_DISTANCE`` of another lane's centerline heading the same way (within
    ``NEIGHBOR_HEADING``); intersection lanes get none.
    """
    num = len(centerlines)
    left, right = np.full(num, -1, dtype=np.int64), np.full(num, -1, dtype=np.int64)
    usable = np.array([len(c) >= 2 for c in centerlines], dtype=bool) & ~is_intersection
    if usable.sum() < 2:
        return left, right
    points, owners, dirs = [], [], []
    for i in np.flatnonzero(usable):
        dense = _densify(centerlines[i], 1.0)
        tangent = np.gradient(dense, axis=0)
        points.append(dense)
        owners.append(np.full(len(dense), i))
        dirs.append(np.arctan2(tangent[:, 1], tangent[:, 0]))
    tree = cKDTree(np.concatenate(points))
    owner_all, dir_all = np.concatenate(owners), np.concatenate(dirs)
    for i in np.flatnonzero(usable):
        line = centerlines[i]
        mid = len(line) // 2 if len(line) > 2 else 0
        seg = line[min(mid + 1, len(line) - 1)] - line[max(min(mid + 1, len(line) - 1) - 1, 0)]
        heading = np.arctan2(seg[1], seg[0])
        normal = np.array([-np.sin(heading), np.cos(heading)])
        for sign, out in ((1.0, left), (-1.0, right)):
            probe = line[mid] + sign * normal * 2.0 * half_widths[i]
            dist, idx = tree.query(probe, k=8, distance_upper_bound=NEIGHBOR_MATCH_DISTANCE)
            for d, j in zip(np.atleast_1d(dist), np.atleast_1d(idx)):
                if np.isfinite(d) and owner_all[j] != i and abs(wrap_angle(dir_all[j] - heading)) < NEIGHBOR_HEADING:
                    out[i] = owner_all[j]
                    break
    return left, right


def _build_map(
    features: dict, dataset: str, path: Path, scene: str, raster: nuscenes_raster.PackedRaster | None, extent: tuple[np.ndarray, np.ndarray],
    raster_margin: float,
) -> MapData:
    """The scenario's map features as a global-frame :class:`MapData`."""
    lane_ids, centerlines, polygons, is_int, lane_types, lane_raw = [], [], [], [], [], []
    lines: list[tuple[np.ndarray, str]] = []
    areas: list[tuple[str, MapLayer, np.ndarray, list[np.ndarray]]] = []
    for fid, feat in features.items():
        if not isinstance(feat, dict) or "type" not in feat:
            raise _err(path, f"map feature {fid} has no type", scene, f"map_features.{fid}")
        ftype = str(feat["type"])
        if ftype in LANE_TYPES:
            line = _as_points(feat.get("polyline"))
            if line is None:
                raise _err(path, f"lane {fid} has no (n, 2+) polyline", scene, f"map_features.{fid}.polyline")
            lane_ids.append(str(fid))
            centerlines.append(line)
            ring = _as_points(feat.get("polygon"))
            polygons.append(_open_ring(ring) if ring is not None and len(ring) >= 3 else None)
            connector = dataset == "nuscenes" and ring is None  # nuScenes lane connectors carry no polygon
            is_int.append(ftype == "LANE_SURFACE_UNSTRUCTURE" or connector or bool(feat.get("interpolating", False)))
            lane_types.append(LANE_TYPES[ftype])
            lane_raw.append(feat)
        elif ftype in LINE_MARKS:
            line = _as_points(feat.get("polyline"))
            if line is not None:
                # the nuScenes / nuPlan converters add the drivable-area outline as "boundary_<k>" solid lines
                lines.append((line, "ROAD_EDGE" if str(fid).startswith(OUTLINE_PREFIX) else LINE_MARKS[ftype]))
        elif ftype in AREA_LAYERS:
            ring = _as_points(feat.get("polygon"))
            if ring is not None and len(ring) >= 3:
                areas.append((str(fid), AREA_LAYERS[ftype], _open_ring(ring), []))

    # lane widths: polygon area / centerline length where a polygon exists
    measured = [
        _ring_area(p) / (2.0 * _polyline_length(c)) for p, c in zip(polygons, centerlines) if p is not None and _polyline_length(c) > 1.0
    ]
    default_half = float(np.clip(np.median(measured), 1.0, 3.0)) if measured else DEFAULT_LANE_HALF_WIDTH
    half_widths = np.full(len(lane_ids), default_half)
    for i, (feat, line) in enumerate(zip(lane_raw, centerlines)):
        if polygons[i] is not None:
            length = _polyline_length(line)
            if length > 1.0:
                half_widths[i] = float(np.clip(_ring_area(polygons[i]) / (2.0 * length), 0.5, 4.0))
            continue
        left_w = _boundary_half_width(line, feat.get("left_boundaries"), features, default_half)
        right_w = _boundary_half_width(line, feat.get("right_boundaries"), features, default_half)
        width = feat.get("width")
        if width is not None and np.size(width) == 2 * len(line):  # Waymo: per-point left / right half widths
            w = np.asarray(width, dtype=np.float64).reshape(len(line), 2)
            left_w = np.where(w[:, 0] > 0, w[:, 0], left_w)
            right_w = np.where(w[:, 1] > 0, w[:, 1], right_w)
        half_widths[i] = float(np.mean((left_w + right_w) / 2))
        normals = _normals(line)
        polygons[i] = np.concatenate([line + normals * left_w[:, None], (line - normals * right_w[:, None])[::-1]]) if len(line) >= 2 else np.zeros((0, 2))

    # mark types: explicit boundaries first, geometry for the rest
    geo_left, geo_right = _associate_marks(centerlines, half_widths, lines)
    unmatched = ["NONE" if inside else "UNKNOWN" for inside in is_int]  # no paint inside intersections
    left_marks = [_boundary_mark(f.get("left_boundaries"), features) or geo_left[i] or unmatched[i] for i, f in enumerate(lane_raw)]
    right_marks = [_boundary_mark(f.get("right_boundaries"), features) or geo_right[i] or unmatched[i] for i, f in enumerate(lane_raw)]

    # topology
    has_topology = any("exit_lanes" in f or "entry_lanes" in f for f in lane_raw)
    if has_topology:
        successors = [_feature_ids(f.get("exit_lanes")) for f in lane_raw]
        predecessors = [_feature_ids(f.get("entry_lanes")) for f in lane_raw]
    else:
        succ_idx, pred_idx = _geometric_topology(centerlines)
        successors = [[lane_ids[j] for j in s] for s in succ_idx]
        predecessors = [[lane_ids[j] for j in p] for p in pred_idx]
    if any("left_neighbor" in f or "right_neighbor" in f for f in lane_raw):
        left_neighbors = [next(iter(_feature_ids(f.get("left_neighbor"))), None) for f in lane_raw]
        right_neighbors = [next(iter(_feature_ids(f.get("right_neighbor"))), None) for f in lane_raw]
    else:
        left_idx, right_idx = _geometric_neighbors(centerlines, half_widths, np.asarray(is_int, dtype=bool))
        left_neighbors = [lane_ids[j] if j >= 0 else None for j in left_idx]
        right_neighbors = [lane_ids[j] if j >= 0 else None for j in right_idx]

    # drivable area
    if raster is not None:
        polys = nuscenes_raster.drivable_polygons(raster, extent[0], extent[1], margin=raster_margin)
        areas += [(f"{RASTER_PREFIX}{k}", MapLayer.DRIVABLE_AREA, shell, holes) for k, (shell, holes) in enumerate(polys)]
    else:
        union = union_rings([p for p in polygons if p is not None], CRACK_CLOSING_RADIUS)
        areas += [(f"{LANE_UNION_PREFIX}{k}", MapLayer.DRIVABLE_AREA, shell, holes) for k, (shell, holes) in enumerate(union)]
    return build_map(
        lane_ids, centerlines, polygons, is_int, lane_types, left_marks, right_marks,
        successors, predecessors, left_neighbors, right_neighbors, areas,
    )


# --------------------------------------------------------------------------------------------- lights


def _traffic_lights(states: Any, length: int, path: Path, scene: str) -> tuple[np.ndarray, np.ndarray]:
    """(L,) controlled lane ids and (L, T) red flags from ``dynamic_map_states``."""
    if not states:
        return np.zeros(0, dtype=object), np.zeros((0, length), dtype=bool)
    if not isinstance(states, dict):
        raise _err(path, f"dynamic_map_states is a {type(states).__name__}, expected a dict", scene, "dynamic_map_states")
    lanes, red = [], []
    for sid, light in states.items():
        status = (light.get("state") or {}).get("object_state") if isinstance(light, dict) else None
        if status is None or len(status) != length:
            raise _err(path, f"traffic light {sid} has no object_state of {length} steps", scene, f"dynamic_map_states.{sid}")
        lane = light.get("lane")
        lanes.append(str(lane if lane is not None else sid))
        red.append([str(s) in RED_STATES for s in status])
    ids = np.empty(len(lanes), dtype=object)
    ids[:] = lanes
    return ids, np.asarray(red, dtype=bool)


# -------------------------------------------------------------------------------------------- adapter


def _is_camera_jpeg(name: str) -> bool:
    return fnmatch.fnmatchcase(name, f"*__{nuscenes_camera.CAMERA_NAME}__*.jpg")


def scenario_keys(keys: Iterable[str], read: Callable[[str], bytes], origin: Callable[[str], str | Path]) -> list[str]:
    """The scenario files among ``keys`` (file paths relative to a root, "/"-separated), by the rules of
    :meth:`ScenarioNetAdapter.discover`; ``read(key)`` gives a ``dataset_mapping.pkl``'s bytes, ``origin(key)`` names
    it in errors. Returns normalised relative keys sorted as paths."""
    by_folder: dict[str, list[str]] = defaultdict(list)
    for key in keys:
        by_folder[posixpath.dirname(key)].append(posixpath.basename(key))
    found: set[str] = set()
    for folder in sorted({d for d, names in by_folder.items() if any(n.endswith(".pkl") for n in names)} | {""}):
        names = by_folder.get(folder, [])
        if DATASET_MAPPING_FILE in names:
            mapping_key = posixpath.join(folder, DATASET_MAPPING_FILE)
            mapping = loads_pickle(read(mapping_key), origin(mapping_key))
            if not isinstance(mapping, dict):
                raise _err(origin(mapping_key), f"top level is a {type(mapping).__name__}, expected a dict {{file name: folder}}")
            found.update(posixpath.normpath(posixpath.join(folder, str(sub or ""), str(name))) for name, sub in mapping.items())
        elif not any(_is_camera_jpeg(n) for n in names):
            found.update(posixpath.join(folder, n) for n in names if n.endswith(".pkl") and n not in DATASET_INDEX_FILES)
    return sorted(found, key=PurePosixPath)


class ScenarioNetAdapter(SourceAdapter):
    """Reads ScenarioNet scenario pickles (any converted dataset, format v1.2 included) into recordings.

    nuScenes extras are found in *companion folders*: the scenario file's own folder and its sibling
    folders (e.g. ``nuscenes_mini_scenarionet/`` beside ``nuscenes_maps/`` and ``nuscenes_cam_front/``).
    A folder holding a drivable-area PNG named as in ``nuscenes_raster.MAP_RASTER_FILES`` supplies
    that map's raster; a folder holding ``*__CAM_FRONT__*.jpg`` images supplies the CAM_FRONT frames of
    its mmdetection3d info pickles. Explicit ``raster_dir`` / ``camera_dir`` replace the search.
    Without a raster (or for other datasets) the drivable area is the closed union of the lane polygons.

    Args:
        raster_dir: folder of nuScenes drivable-area PNGs.
        camera_dir: folder of mmdetection3d info pickles and their CAM_FRONT JPEGs.
        raster_margin: metres of raster kept around the log's extent.
    """

    name = "scenarionet"

    def __init__(self, raster_dir: str | Path | None = None, camera_dir: str | Path | None = None, raster_margin: float = 120.0):
        self.raster_dir = Path(raster_dir) if raster_dir else None
        self.camera_dir = Path(camera_dir) if camera_dir else None
        self.raster_margin = float(raster_margin)
        self._frames: dict[Path, list[nuscenes_camera.CameraFrame]] = {}

    def discover(self, root: Path) -> list[Path]:
        """The scenario files at ``root`` (a single ``.pkl`` file, or a folder searched recursively), sorted.

        A folder holding ``dataset_mapping.pkl`` (ScenarioNet's dataset layout, also of merged
        datasets whose files live in nested worker folders) contributes the files its mapping lists,
        ``folder / mapping[name] / name``; any other folder contributes every ``*.pkl`` in it (any
        name, not only ``sd_*``), except ScenarioNet's ``dataset_summary.pkl`` and the mmdetection3d
        info pickles of camera folders (folders holding ``*__CAM_FRONT__*.jpg``). Files a mapping
        lists but that are missing are kept, so that loading them is recorded as a failure.
        """
        root = Path(root)
        if root.is_file():
            return [root]
        keys = [p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()]
        return sorted({(root / k).resolve() for k in scenario_keys(keys, lambda k: (root / k).read_bytes(), lambda k: root / k)})

    def discover_keys(self, keys: list[str], read: Callable[[str], bytes]) -> list[str]:
        """:meth:`discover` over an object store's listing (a root that is one object gives ``[""]``)."""
        return [""] if keys == [""] else scenario_keys(keys, read, lambda k: k)

    def item_objects(self, item: str, mirror: SourceMirror) -> Listing:
        """The scenario file, and in its folder and the folder's siblings (:meth:`companion_dirs`) the nuScenes
        drivable-area rasters and the camera folders' info pickles and JPEGs."""
        objects = mirror.files_below(item)
        folder = posixpath.dirname(item)
        parent = posixpath.dirname(folder)
        dirs = [folder] + ([d for d in mirror.children(parent)[1] if d != folder] if folder else [])
        rasters = set(nuscenes_raster.MAP_RASTER_FILES.values())
        for d in dirs:
            files = mirror.children(d)[0]
            names = {k: posixpath.basename(k) for k in files}
            camera = any(_is_camera_jpeg(n) for n in names.values())
            objects.update({k: v for k, v in files.items()
                            if names[k] in rasters or (camera and names[k].endswith((".pkl", ".jpg")))})
        return objects

    @staticmethod
    def companion_dirs(item: Path) -> list[Path]:
        """The scenario's folder, then its sibling folders (sorted)."""
        folder = Path(item).parent
        siblings = sorted(d for d in folder.parent.iterdir() if d.is_dir() and d != folder) if folder.parent != folder else []
        return [folder] + siblings

    def raster_file(self, item: Path, map_location: str) -> Path | None:
        """The drivable-area PNG of ``map_location`` for scenario file ``item``, or None."""
        for folder in [self.raster_dir] if self.raster_dir else self.companion_dirs(item):
            path = nuscenes_raster.raster_path(folder, map_location)
            if path is not None:
                return path
        return None

    def camera_frames(self, item: Path) -> list[nuscenes_camera.CameraFrame]:
        """The CAM_FRONT frames available to scenario file ``item`` (each folder loaded once)."""
        if self.camera_dir:
            folders = [self.camera_dir]
        else:
            folders = [d for d in self.companion_dirs(item) if next(d.glob(f"*__{nuscenes_camera.CAMERA_NAME}__*.jpg"), None)]
        frames = []
        for folder in folders:
            if folder not in self._frames:
                self._frames[folder] = nuscenes_camera.load_camera_frames(folder)
            frames += self._frames[folder]
        return frames

    def load(self, item: Path) -> Recording:
        item = Path(item)
        data = load_pickle(item)
        if not isinstance(data, dict):
            raise _err(item, f"top level is a {type(data).__name__}, expected a dict")
        for key in ("tracks", "metadata", "map_features"):
            if not isinstance(data.get(key), dict):
                raise _err(item, f"missing or malformed '{key}'", None, key)
        meta = data["metadata"]
        scene = str(data.get("id", meta.get("scenario_id", item.stem)))
        dataset = str(meta.get("dataset", "unknown")).lower()
        data_license = license_text(dataset, item, "metadata.dataset")  # an unknown dataset is refused, not guessed
        tracks = data["tracks"]
        sdc = str(meta.get("sdc_id", ""))
        if sdc not in tracks:
            raise _err(item, f"sdc_id {sdc!r} is not a track", scene, "metadata.sdc_id")
        length = data.get("length")
        if not isinstance(length, (int, np.integer)) or length < 1:
            raise _err(item, f"length {length!r} is not a positive step count", scene, "length")
        length = int(length)
        ts = _time_axis(data, item, scene, length)

        agent_ids = [str(k) for k in tracks if str(k) != sdc]
        arrays = _stack_tracks(tracks, [sdc] + agent_ids, length, item, scene)
        light_ids, light_red = _traffic_lights(data.get("dynamic_map_states"), length, item, scene)
        plan = _resample_plan(ts)
        if plan is None:
            ts = ts[0] + np.arange(len(ts)) * AGENT_DT  # snapped onto the exact grid
        else:
            ts, left, w = plan
            valid = _interp_valid(arrays["valid"], left, w)
            arrays = {k: (_interp(v, left, w, angle=(k == "heading")) if k != "valid" else valid) for k, v in arrays.items()}
            light_red = light_red[:, np.where(w >= 0.5, left + 1, left)]
        if dataset == "nuscenes":
            end = nuscenes_ego_end(arrays["position"][0])
            arrays = {k: v[:, :end] for k, v in arrays.items()}
            ts, light_red = ts[:end], light_red[:, :end]
        observed = arrays["valid"].any(axis=1)
        observed[0] = True  # tracks never valid in the (resampled / cut) span carry nothing: not kept
        arrays = {k: v[observed] for k, v in arrays.items()}
        agent_ids = [tid for tid, keep in zip(agent_ids, observed[1:]) if keep]
        valid = arrays["valid"]
        for key in ("position", "heading", "velocity"):
            mask = valid[..., None] if arrays[key].ndim == 3 else valid
            arrays[key] = np.where(mask, arrays[key], 0.0)

        if not valid[0].all():
            raise _err(item, f"ego track {sdc} is invalid at {int((~valid[0]).sum())} steps", scene, f"tracks.{sdc}.state.valid")
        ego_poses, ego_vel, ego_acc, ego_size = _ego_arrays(arrays, dataset)
        objects = _object_arrays(arrays, [str(tracks[t].get("type", "UNSET")) for t in agent_ids], dataset)
        track_ids = np.empty(len(agent_ids), dtype=object)
        track_ids[:] = agent_ids

        # map; non-finite ego poses stay NaN: windowing skips the windows touching them, naming scene, field and step
        finite = np.isfinite(ego_poses).all(axis=1)
        if not finite.any():
            raise _err(item, "the ego pose is non-finite at every step", scene, f"tracks.{sdc}.state.position")
        extent = (ego_poses[finite, :2].min(axis=0), ego_poses[finite, :2].max(axis=0))
        map_location = str(meta.get("map", "unknown"))
        # newer converters shift a scenario so that the ego starts at (0, 0): then it is not in map coordinates
        global_frame = dataset == "nuscenes" and not np.allclose(arrays["position"][0, np.argmax(finite)], 0.0)
        raster = None
        if global_frame:
            raster_file = self.raster_file(item, map_location)
            raster = nuscenes_raster.load_packed_raster(raster_file) if raster_file is not None else None
        map_data = _build_map(data["map_features"], dataset, item, scene, raster, extent, self.raster_margin)

        rec = Recording(
            log_id=scene,
            source=dataset,
            map_location=map_location,
            license=data_license,
            origin_file=str(item),
            timestamps_us=np.round(ts * 1e6).astype(np.int64),
            ego_poses=ego_poses,
            ego_velocities=ego_vel,
            ego_accelerations=ego_acc,
            ego_size=ego_size,
            track_ids=track_ids,
            **objects,
            map=map_data,
            traffic_light_lane_ids=light_ids,
            traffic_light_red=light_red,
        )
        if global_frame:
            for frame in self.camera_frames(item):
                step = nuscenes_camera.matching_step(frame, rec, str(meta.get("date", "")))
                if step is not None:
                    rec.cameras[step] = frame.camera
        return rec
