"""Argoverse 2 adapters: sensor-dataset logs and motion-forecasting scenarios -> :class:`Recording`.

Sensor dataset (``<split>/<log_id>/``): ``annotations.feather`` (or ``annotations_with_ego.feather``)
holds 10 Hz 3D cuboids in the ego frame of each lidar sweep; ``city_SE3_egovehicle.feather`` the
ego->city pose (AV2's ego frame origin is the rear axle); ``map/log_map_archive_*.json`` the vector
map. Sweeps (about 10 Hz, with millisecond jitter) are placed on a uniform 0.1 s grid starting at
the first sweep; boxes go to the city frame with the exact ego pose of their sweep, the ego pose of
each grid step is interpolated from the high-rate pose stream. Velocities and accelerations are
central finite differences on the grid (one-sided at track ends).

Motion forecasting (``<split>/<scenario_id>/scenario_*.parquet`` + ``log_map_archive_*.json``):
11 s at 10 Hz, the ego is track ``AV``; there are no box sizes, so every object gets the typical
size of its class (``MF_DEFAULT_SIZES``).
"""

from __future__ import annotations

import fnmatch
import json
import posixpath
import re
from pathlib import Path, PurePosixPath
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyarrow.parquet as pq

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scene.datatypes import AGENT_DT, MapData, MapLayer
from fte_pipeline.sources.base import Recording, SourceAdapter, SourceError
from fte_pipeline.sources.kinematics import ego_dynamics, masked_derivative
from fte_pipeline.scene.provenance import MAP_PREFIX
from fte_pipeline.sources.licenses import license_text
from fte_pipeline.sources.map_ops import build_map, centerline_from_boundaries, lane_polygon

AV2_LICENSE = license_text("av2")
#: AV2 ego vehicle cuboid (the EGO_VEHICLE rows of ``annotations_with_ego.feather``): length, width, height.
AV2_EGO_SIZE = (4.877, 2.0, 1.473)
STEP_NS = int(round(AGENT_DT * 1e9))
#: files that make a folder an AV2 sensor log (any one suffices for discovery).
LOG_MARKERS = ("city_SE3_egovehicle.feather", "annotations.feather", "annotations_with_ego.feather")
#: a sweep may be this far from its 0.1 s grid step.
MAX_JITTER_NS = 25_000_000

#: AV2 annotation category -> NAVSIM / nuPlan object type (two-wheelers are "bicycle" as in nuPlan).
AV2_CATEGORY_TO_TYPE = {
    "REGULAR_VEHICLE": "vehicle",
    "LARGE_VEHICLE": "vehicle",
    "BUS": "vehicle",
    "SCHOOL_BUS": "vehicle",
    "ARTICULATED_BUS": "vehicle",
    "BOX_TRUCK": "vehicle",
    "TRUCK": "vehicle",
    "TRUCK_CAB": "vehicle",
    "VEHICULAR_TRAILER": "vehicle",
    "RAILED_VEHICLE": "vehicle",
    "PEDESTRIAN": "pedestrian",
    "OFFICIAL_SIGNALER": "pedestrian",
    "STROLLER": "pedestrian",
    "WHEELCHAIR": "pedestrian",
    "BICYCLE": "bicycle",
    "BICYCLIST": "bicycle",
    "MOTORCYCLE": "bicycle",
    "MOTORCYCLIST": "bicycle",
    "WHEELED_DEVICE": "bicycle",
    "WHEELED_RIDER": "bicycle",
    "CONSTRUCTION_CONE": "traffic_cone",
    "CONSTRUCTION_BARREL": "barrier",
    "BOLLARD": "barrier",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": "czone_sign",
    "MOBILE_PEDESTRIAN_SIGN": "czone_sign",
    "MESSAGE_BOARD_TRAILER": "czone_sign",
    "TRAFFIC_LIGHT_TRAILER": "czone_sign",
    "SIGN": "generic_object",
    "STOP_SIGN": "generic_object",
    "DOG": "generic_object",
    "ANIMAL": "generic_object",
}
#: motion-forecasting object_type -> NAVSIM type.
MF_TYPE_TO_TYPE = {
    "vehicle": "vehicle",
    "bus": "vehicle",
    "pedestrian": "pedestrian",
    "cyclist": "bicycle",
    "motorcyclist": "bicycle",
    "riderless_bicycle": "bicycle",
    "static": "generic_object",
    "background": "generic_object",
    "construction": "barrier",
    "unknown": "generic_object",
}
#: typical (length, width, height) per type for motion-forecasting tracks, which carry no sizes.
MF_DEFAULT_SIZES = {
    "vehicle": (4.5, 2.0, 1.6),
    "pedestrian": (0.7, 0.7, 1.8),
    "bicycle": (2.0, 0.7, 1.7),
    "barrier": (1.0, 1.0, 1.0),
    "generic_object": (1.0, 1.0, 1.0),
}

_ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
_POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
_MF_COLUMNS = ("track_id", "object_type", "timestep", "position_x", "position_y", "heading", "velocity_x", "velocity_y", "start_timestamp")


def _columns(table: pa.Table, path: Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    missing = [c for c in names if c not in table.column_names]
    if missing:
        raise SourceError(path, f"missing column(s) {missing}", field=missing[0])
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in names}


def _read_feather(path: Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    try:
        table = feather.read_table(str(path))
    except (pa.ArrowException, OSError) as exc:
        raise SourceError(path, f"unreadable Feather file ({type(exc).__name__}: {exc})") from None
    return _columns(table, path, names)


def _rotation_matrices(qw, qx, qy, qz) -> np.ndarray:
    """(n, 3, 3) rotation matrices of (n,) unit quaternions (w, x, y, z)."""
    return np.stack(
        [
            np.stack([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)], -1),
            np.stack([2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)], -1),
            np.stack([2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)], -1),
        ],
        axis=-2,
    )


def _yaw_of_matrix(r: np.ndarray) -> np.ndarray:
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def _xy(points: list[dict], path: Path, where: str) -> np.ndarray:
    try:
        return np.array([(p["x"], p["y"]) for p in points], dtype=np.float64).reshape(-1, 2)
    except (KeyError, TypeError, ValueError) as exc:
        raise SourceError(path, f"bad point list ({exc})", field=where) from None


def load_av2_map(path: Path) -> MapData:
    """The city-frame :class:`MapData` of an AV2 map JSON (sensor or motion-forecasting archive)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SourceError(path, f"unreadable map JSON ({exc})") from None
    for key in ("lane_segments", "drivable_areas", "pedestrian_crossings"):
        if not isinstance(data.get(key), dict):
            raise SourceError(path, "missing or malformed map layer", field=key)

    def order(d: dict) -> list[str]:
        return sorted(d, key=lambda k: (0, int(k), "") if str(k).isdigit() else (1, 0, str(k)))

    segs = data["lane_segments"]
    ids, centerlines, polygons, is_int, types, lmarks, rmarks, succ, pred, lnb, rnb = ([] for _ in range(11))
    for key in order(segs):
        lane = segs[key]
        where = f"lane_segments.{key}"
        try:
            left = _xy(lane["left_lane_boundary"], path, where + ".left_lane_boundary")
            right = _xy(lane["right_lane_boundary"], path, where + ".right_lane_boundary")
            ids.append(str(lane.get("id", key)))
            centerlines.append(_xy(lane["centerline"], path, where + ".centerline") if "centerline" in lane else centerline_from_boundaries(left, right))
            polygons.append(lane_polygon(left, right))
            is_int.append(bool(lane["is_intersection"]))
            types.append(str(lane.get("lane_type", "UNKNOWN")))
            lmarks.append(str(lane.get("left_lane_mark_type", "UNKNOWN")))
            rmarks.append(str(lane.get("right_lane_mark_type", "UNKNOWN")))
            succ.append([str(x) for x in lane.get("successors") or []])
            pred.append([str(x) for x in lane.get("predecessors") or []])
            lnb.append(None if lane.get("left_neighbor_id") is None else str(lane["left_neighbor_id"]))
            rnb.append(None if lane.get("right_neighbor_id") is None else str(lane["right_neighbor_id"]))
        except KeyError as exc:
            raise SourceError(path, f"lane segment lacks {exc}", field=f"{where}.{exc.args[0]}") from None
    areas: list[tuple[str, MapLayer, np.ndarray, list[np.ndarray]]] = []
    for key in order(data["drivable_areas"]):
        ring = _xy(data["drivable_areas"][key].get("area_boundary", []), path, f"drivable_areas.{key}.area_boundary")
        if len(ring) >= 3:
            areas.append((f"{MAP_PREFIX}{key}", MapLayer.DRIVABLE_AREA, ring, []))
    for key in order(data["pedestrian_crossings"]):
        xing = data["pedestrian_crossings"][key]
        e1 = _xy(xing.get("edge1", []), path, f"pedestrian_crossings.{key}.edge1")
        e2 = _xy(xing.get("edge2", []), path, f"pedestrian_crossings.{key}.edge2")
        if len(e1) >= 2 and len(e2) >= 2:
            areas.append((f"crosswalk_{key}", MapLayer.CROSSWALK, np.concatenate([e1, e2[::-1]]), []))
    return build_map(ids, centerlines, polygons, is_int, types, lmarks, rmarks, succ, pred, lnb, rnb, areas)


def _map_file(folder: Path) -> Path:
    files = sorted(folder.glob("log_map_archive_*.json"))
    if not files:
        raise SourceError(folder, "no log_map_archive_*.json map file", field="map")
    return files[0]


def _city(map_file: Path, fallback: str) -> str:
    match = re.search(r"____([A-Z]{3})_city_\d+", map_file.name)
    return match.group(1) if match else fallback


class AV2SensorAdapter(SourceAdapter):
    """Argoverse 2 sensor-dataset logs (the native ``<split>/<log_id>/`` layout)."""

    name = "av2"

    def discover(self, root: Path) -> list[Path]:
        """Every log folder below ``root``: a folder holding any of ``LOG_MARKERS`` (a log missing the others fails at load)."""
        return sorted({p.parent for name in LOG_MARKERS for p in Path(root).rglob(name)})

    def discover_keys(self, keys: list[str], read: Callable[[str], bytes]) -> list[str]:
        return sorted({posixpath.dirname(k) for k in keys if posixpath.basename(k) in LOG_MARKERS}, key=PurePosixPath)

    def load(self, item: Path) -> Recording:
        item = Path(item)
        ann_path = next((item / n for n in ("annotations.feather", "annotations_with_ego.feather") if (item / n).exists()), None)
        if ann_path is None:
            raise SourceError(item, "no annotations.feather or annotations_with_ego.feather", field="annotations")
        ann = _read_feather(ann_path, _ANNOTATION_COLUMNS)
        pose_path = item / "city_SE3_egovehicle.feather"
        if not pose_path.exists():
            raise SourceError(pose_path, "missing: the log has no ego poses", field="city_SE3_egovehicle")
        pose = _read_feather(pose_path, _POSE_COLUMNS)
        map_path = _map_file(item / "map")
        city_map = load_av2_map(map_path)

        category = ann["category"].astype(str)
        ego_rows = category == "EGO_VEHICLE"
        ego_size = np.array(AV2_EGO_SIZE) if not ego_rows.any() else np.array(
            [ann["length_m"][ego_rows][0], ann["width_m"][ego_rows][0], ann["height_m"][ego_rows][0]], dtype=np.float64
        )
        rows = ~ego_rows
        ann = {k: v[rows] for k, v in ann.items()}
        category = category[rows]

        # Uniform 0.1 s grid from the first to the last sweep.
        sweeps = np.unique(ann["timestamp_ns"].astype(np.int64))
        if len(sweeps) == 0:
            raise SourceError(ann_path, "no annotated sweeps", field="timestamp_ns")
        start = int(sweeps[0])
        sweep_step = np.round((sweeps - start) / STEP_NS).astype(np.int64)
        jitter = np.abs(sweeps - (start + sweep_step * STEP_NS))
        if np.any(jitter > MAX_JITTER_NS) or np.any(np.diff(sweep_step) == 0):
            bad = int(sweeps[np.argmax(jitter)])
            raise SourceError(ann_path, f"sweeps are not on a 10 Hz grid (timestamp {bad})", field="timestamp_ns")
        num_steps = int(sweep_step[-1]) + 1
        grid_ns = start + np.arange(num_steps, dtype=np.int64) * STEP_NS

        # Ego poses: exact rows for the sweeps (box transforms), interpolation for the grid.
        order = np.argsort(pose["timestamp_ns"], kind="stable")
        pose = {k: v[order] for k, v in pose.items()}
        pts = pose["timestamp_ns"].astype(np.int64)
        if len(pts) == 0 or grid_ns[0] < pts[0] or grid_ns[-1] > pts[-1]:
            raise SourceError(pose_path, "ego poses do not cover the annotated sweeps", field="timestamp_ns")
        nearest = np.clip(np.searchsorted(pts, sweeps), 0, len(pts) - 1)
        nearest = np.where(np.abs(pts[np.maximum(nearest - 1, 0)] - sweeps) < np.abs(pts[nearest] - sweeps), np.maximum(nearest - 1, 0), nearest)
        if np.any(np.abs(pts[nearest] - sweeps) > 5_000_000):
            raise SourceError(pose_path, "no ego pose within 5 ms of an annotated sweep", field="timestamp_ns")
        rot_all = _rotation_matrices(pose["qw"], pose["qx"], pose["qy"], pose["qz"])
        trans_all = np.stack([pose["tx_m"], pose["ty_m"], pose["tz_m"]], axis=1)
        yaw_all = _yaw_of_matrix(rot_all)
        yaw_unwrapped = np.unwrap(np.where(np.isfinite(yaw_all), yaw_all, 0.0))
        yaw_unwrapped = np.where(np.isfinite(yaw_all), yaw_unwrapped, np.nan)
        t_rel = (pts - start).astype(np.float64)
        g_rel = (grid_ns - start).astype(np.float64)
        ego_poses = np.stack(
            [np.interp(g_rel, t_rel, trans_all[:, 0]), np.interp(g_rel, t_rel, trans_all[:, 1]), wrap_angle(np.interp(g_rel, t_rel, yaw_unwrapped))],
            axis=1,
        )
        ego_vel, ego_acc = ego_dynamics(ego_poses)

        # Boxes: sweep ego frame -> city frame.
        sweep_of_row = np.searchsorted(sweeps, ann["timestamp_ns"].astype(np.int64))
        ego_row = nearest[sweep_of_row]
        box_rot = _rotation_matrices(ann["qw"], ann["qx"], ann["qy"], ann["qz"])
        box_t = np.stack([ann["tx_m"], ann["ty_m"], ann["tz_m"]], axis=1)
        city_t = np.einsum("nij,nj->ni", rot_all[ego_row], box_t) + trans_all[ego_row]
        city_yaw = _yaw_of_matrix(np.einsum("nij,njk->nik", rot_all[ego_row], box_rot))
        step = sweep_step[sweep_of_row]

        track_ids, track_of_row = np.unique(ann["track_uuid"].astype(str), return_inverse=True)
        n = len(track_ids)
        if len(np.unique(track_of_row * num_steps + step)) != len(step):
            raise SourceError(ann_path, "a track has two boxes in one sweep", field="track_uuid")
        poses = np.full((n, num_steps, 3), np.nan)
        poses[track_of_row, step] = np.stack([city_t[:, 0], city_t[:, 1], city_yaw], axis=1)
        valid = np.zeros((n, num_steps), dtype=bool)
        valid[track_of_row, step] = True
        velocities = masked_derivative(poses[..., :2], valid & np.isfinite(poses).all(axis=-1))
        first = np.lexsort((step, track_of_row))
        first_row = first[np.concatenate([[True], np.diff(track_of_row[first]) != 0])]
        sizes = np.stack([ann["length_m"], ann["width_m"], ann["height_m"]], axis=1)[first_row].astype(np.float64)
        cats = category[first_row]
        types = np.array([AV2_CATEGORY_TO_TYPE.get(c, "generic_object") for c in cats], dtype=object)

        return Recording(
            log_id=item.name,
            source=self.name,
            map_location=_city(map_path, "unknown"),
            license=AV2_LICENSE,
            origin_file=str(item),
            timestamps_us=(grid_ns // 1000).astype(np.int64),
            ego_poses=ego_poses,
            ego_velocities=ego_vel,
            ego_accelerations=ego_acc,
            ego_size=ego_size,
            track_ids=track_ids.astype(object),
            track_types=types,
            track_sizes=sizes,
            track_poses=poses,
            track_velocities=velocities,
            track_valid=valid,
            map=city_map,
        )


class AV2MotionForecastingAdapter(SourceAdapter):
    """Argoverse 2 motion-forecasting scenarios (``<split>/<scenario_id>/scenario_<id>.parquet`` + map)."""

    name = "av2_motion"

    def discover(self, root: Path) -> list[Path]:
        return sorted(p.parent for p in Path(root).rglob("scenario_*.parquet"))

    def discover_keys(self, keys: list[str], read: Callable[[str], bytes]) -> list[str]:
        return sorted((posixpath.dirname(k) for k in keys if fnmatch.fnmatchcase(posixpath.basename(k), "scenario_*.parquet")),
                      key=PurePosixPath)

    def load(self, item: Path) -> Recording:
        item = Path(item)
        files = sorted(item.glob("scenario_*.parquet"))
        if not files:
            raise SourceError(item, "no scenario_*.parquet file", field="scenario")
        path = files[0]
        try:
            table = pq.read_table(str(path))
        except (pa.ArrowException, OSError) as exc:
            raise SourceError(path, f"unreadable Parquet file ({type(exc).__name__}: {exc})") from None
        col = _columns(table, path, _MF_COLUMNS)
        city = str(table.column("city")[0]) if "city" in table.column_names and table.num_rows else "unknown"
        steps = col["timestep"].astype(np.int64)
        if len(steps) == 0 or steps.min() < 0:
            raise SourceError(path, "no rows or negative timestep", field="timestep")
        num_steps = int(steps.max()) + 1
        start_ns = int(col["start_timestamp"][0])
        ids = col["track_id"].astype(str)
        is_ego = ids == "AV"
        if not is_ego.any():
            raise SourceError(path, "no ego track 'AV'", field="track_id")
        state = np.stack([col["position_x"], col["position_y"], col["heading"]], axis=1).astype(np.float64)
        ego_poses = np.full((num_steps, 3), np.nan)
        ego_poses[steps[is_ego]] = state[is_ego]
        ego_vel, ego_acc = ego_dynamics(ego_poses)

        others = ~is_ego
        track_ids, track_of_row = np.unique(ids[others], return_inverse=True)
        n = len(track_ids)
        poses = np.full((n, num_steps, 3), np.nan)
        poses[track_of_row, steps[others]] = state[others]
        vel = np.zeros((n, num_steps, 2))
        vel[track_of_row, steps[others]] = np.stack([col["velocity_x"], col["velocity_y"]], axis=1)[others]
        valid = np.zeros((n, num_steps), dtype=bool)
        valid[track_of_row, steps[others]] = True
        _, first_row = np.unique(track_of_row, return_index=True)
        raw_types = col["object_type"].astype(str)[others][first_row]
        types = np.array([MF_TYPE_TO_TYPE.get(t, "generic_object") for t in raw_types], dtype=object)
        sizes = np.array([MF_DEFAULT_SIZES[t] for t in types], dtype=np.float64).reshape(n, 3)
        return Recording(
            log_id=item.name,
            source=self.name,
            map_location=city,
            license=AV2_LICENSE,
            origin_file=str(path),
            timestamps_us=((start_ns + np.arange(num_steps, dtype=np.int64) * STEP_NS) // 1000).astype(np.int64),
            ego_poses=ego_poses,
            ego_velocities=ego_vel,
            ego_accelerations=ego_acc,
            ego_size=np.array(AV2_EGO_SIZE),
            track_ids=track_ids.astype(object),
            track_types=types,
            track_sizes=sizes,
            track_poses=poses,
            track_velocities=vel,
            track_valid=valid,
            map=load_av2_map(_map_file(item)),
        )
