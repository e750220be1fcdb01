"""The ``navsim`` source: OpenScene log pickles + nuPlan map GeoPackages -> canonical scenes.

``fte ingest --sources navsim:$OPENSCENE_DATA_ROOT/navsim_logs/<split>`` ingests every log of a split
(or those of a NAVSIM scene filter, ``navsim_scene_filter``) with NAVSIM's own windows and tokens
(:mod:`fte_pipeline.sources.navsim_log`). Per window (frames 0..13, current frame 3 = t0):

* ego: frame poses from ``ego2global_*`` (pyquaternion yaw), history = frames 0..3 and the 8 GT poses
  = frames 4..11 relative to frame 3; velocity / acceleration = ``ego_dynamic_state`` of each frame
  (rear axle, that frame's body frame); size = the Pacifica of ``NavSimScenario``; command = the log's
  ``driving_command`` (``command_source = "log"``).
* agents: ``anns`` boxes to global with the frame's ego pose (navsim ``annotations_to_detection_tracks``),
  then per ``track_token`` linearly interpolated (x, y, unwrapped heading, vx, vy) on the 0.1 s grid from
  the 2 Hz sightings at nominal times k * 0.5 s, as NAVSIM's metric caching does
  (``_interpolate_gt_observation``): frames 3..13 for t = 0..5 s, frames 0..3 for the 1.5 s history; a
  track exists only between its first and last sighting of a segment, a single sighting is held over
  the whole segment; static classes get zero velocity; size and class from the first sighting.
* traffic lights: ``traffic_lights`` (lane-connector id, red) of frames 3..11 (2 Hz).
* map: the location's ``map.gpkg`` (:mod:`fte_pipeline.sources.nuplan_map`, decoded once per process),
  cropped once per log and then per scene; route and centerline from the current frame's
  ``roadblock_ids`` with NAVSIM's route correction (:mod:`fte_pipeline.sources.nuplan_route`).
* camera: ``CAM_F0`` of frame 3 from ``sensor_blobs/<split>/`` (missing file -> no camera).
"""

from __future__ import annotations

import functools
import os
import posixpath
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from shapely.geometry import Polygon

from fte_pipeline.geometry.se2 import rotate, to_local, vectors_to_local, wrap_angle
from fte_pipeline.runner.stage import Failure
from fte_pipeline.scene.datatypes import (
    AGENT_TIMES,
    COMMANDS,
    OBJECT_TYPES,
    STATIC_TYPES,
    Agents,
    Camera,
    EgoState,
    MapData,
    Route,
    Scene,
    TrafficLights,
)
from fte_pipeline.sources.base import Recording, SourceAdapter, SourceError
from fte_pipeline.sources.map_ops import crop_map, transform_map
from fte_pipeline.sources.navsim_log import SceneFilter, ego_pose, load_scene_filter, read_log, resolve_filter_path, select_windows
from fte_pipeline.runner.storage import is_uri, split_uri
from fte_pipeline.sources.nuplan_map import MAP_VERSION, NuPlanMap, load_map, map_file, maps_root
from fte_pipeline.sources.nuplan_route import navsim_route
from fte_pipeline.sources.nuscenes_camera import jpeg_size
from fte_pipeline.sources.route import build_route
from fte_pipeline.sources.store_mirror import Listing, Mirrors, SourceMirror, join_key
from fte_pipeline.sources.windowing import part_range

LICENSE = "CC BY-NC-SA 4.0 (nuPlan / OpenScene terms of use)"
#: nuplan-devkit ``get_pacifica_parameters``: length, width, height (m) and rear axle -> box centre (m).
PACIFICA_SIZE = np.array([5.176, 2.297, 1.777])
PACIFICA_REAR_AXLE_TO_CENTER = 1.461
FRAME_S = 0.5
#: frames of the window: history 0..3, t0 = 3, GT poses 4..11, agent future 3..13, lights 3..11.
T0_FRAME = 3
#: extra metres of map kept around a log's ego path before the per-scene crop.
LOG_MAP_MARGIN_M = 50.0


@dataclass
class NavsimOptions:
    """The ingest options this source reads (see ``IngestConfig``)."""

    scene_filter: str = ""
    maps_root: str = ""
    sensor_root: str = ""
    max_scenes: int = 0


def _frame_boxes(frame: dict, pose: np.ndarray, path: Path, token: str) -> tuple[dict[str, Any], list[Failure]]:
    """Global boxes of one frame: ids (n,), types (n,), centres (n, 3) x, y, heading, sizes (n, 3), vel (n, 2)."""
    anns = frame.get("anns")
    failures: list[Failure] = []
    if anns is None:
        raise SourceError(path, "frame has no 'anns' (a test-split log without annotations cannot be scored)", scene=token, field="anns")
    try:
        boxes = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7)
        names = [str(x) for x in np.asarray(anns["gt_names"]).reshape(-1)]
        vel = np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3)
        tracks = [str(x) for x in anns["track_tokens"]]
    except (KeyError, ValueError, TypeError) as exc:
        raise SourceError(path, f"bad annotations ({type(exc).__name__}: {exc})", scene=str(frame["token"]), field="anns") from None
    if not (len(boxes) == len(names) == len(vel) == len(tracks)):
        raise SourceError(path, f"annotation lengths differ: {len(boxes)} boxes, {len(names)} names, {len(vel)} velocities, {len(tracks)} tracks",
                          scene=str(frame["token"]), field="anns")
    known = np.array([n in OBJECT_TYPES for n in names], dtype=bool)
    for k in np.flatnonzero(~known):
        failures.append(Failure(str(path), f"box of track {tracks[k]} dropped: class {names[k]!r} is not a NAVSIM class", token, "anns.gt_names"))
    boxes, vel = boxes[known], vel[known]
    xy = rotate(boxes[:, :2], pose[2]) + pose[:2]
    heading = wrap_angle(wrap_angle(boxes[:, 6] + pose[2]))
    return {
        "ids": [t for t, ok in zip(tracks, known) if ok],
        "types": [n for n, ok in zip(names, known) if ok],
        "centres": np.column_stack([xy, heading]),
        "sizes": boxes[:, 3:6],
        "vel": rotate(np.nan_to_num(vel[:, :2]), pose[2]),
    }, failures


def interpolate_segment(state: np.ndarray, seen: np.ndarray, frame_times: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NAVSIM's ``StateInterpolator`` for N tracks at once.

    Args:
        state: (N, F, 5) x, y, heading, vx, vy at the F frames (meaningless where not ``seen``).
        seen: (N, F) bool, the track was annotated in that frame.
        frame_times: (F,) increasing nominal frame times, s.
        grid: (G,) query times within [frame_times[0], frame_times[-1]], s.

    Returns:
        (N, G, 5) states linearly interpolated between consecutive sightings (heading unwrapped over the
        sightings, result wrapped), and (N, G) validity: inside [first, last] sighting, or everywhere for a
        track seen once (held constant, as NAVSIM's metric cache does).
    """
    n, f = seen.shape
    idx = np.arange(f)
    prev = np.maximum.accumulate(np.where(seen, idx, -1), axis=1)  # last sighting at or before each frame
    nxt = np.minimum.accumulate(np.where(seen, idx, f)[:, ::-1], axis=1)[:, ::-1]  # first at or after
    # unwrap heading over the sightings only: fill gaps with the previous sighting (zero steps), then unwrap
    fill = np.where(prev >= 0, prev, np.where(nxt < f, nxt, 0))
    rows = np.arange(n)[:, None]
    heading = np.unwrap(state[rows, fill, 2], axis=1)
    st = state.copy()
    st[..., 2] = heading
    left = np.clip(np.searchsorted(frame_times, grid, side="right") - 1, 0, f - 1)  # frame at or before t
    exact = np.isclose(frame_times[left], grid)
    right = np.where(exact, left, np.minimum(left + 1, f - 1))
    a, b = prev[:, left], nxt[:, right]  # (N, G)
    valid = (a >= 0) & (b < f)
    a_safe, b_safe = np.maximum(a, 0), np.minimum(b, f - 1)
    span = frame_times[b_safe] - frame_times[a_safe]
    w = np.divide(grid[None] - frame_times[a_safe], span, out=np.zeros_like(span), where=span > 0)
    out = st[rows, a_safe] * (1 - w[..., None]) + st[rows, b_safe] * w[..., None]
    once = seen.sum(axis=1) == 1
    if once.any():
        only = np.argmax(seen[once], axis=1)
        out[once] = st[np.flatnonzero(once), only][:, None, :]
        valid[once] = True
    out[..., 2] = wrap_angle(out[..., 2])
    return out, valid


def window_agents(boxes: list[dict], poses: np.ndarray, path: Path, token: str, radius: float) -> tuple[Agents, list[Failure]]:
    """Agents of a 14-frame window on ``AGENT_TIMES`` in the ego t0 frame, from the frames' global boxes
    (``_frame_boxes``) and ego ``poses`` (14, 3)."""
    failures: list[Failure] = []
    first: dict[str, tuple[str, np.ndarray]] = {}
    for b in boxes[T0_FRAME:] + boxes[:T0_FRAME]:  # size and class from the first sighting, future first
        for k, tid in enumerate(b["ids"]):
            first.setdefault(tid, (b["types"][k], b["sizes"][k]))
    ids = sorted(first)
    if not ids:
        return Agents.empty(), failures
    order = {tid: i for i, tid in enumerate(ids)}
    n, f = len(ids), len(boxes)
    state = np.zeros((n, f, 5))
    seen = np.zeros((n, f), dtype=bool)
    for j, b in enumerate(boxes):
        rows = np.array([order[t] for t in b["ids"]], dtype=np.int64)
        if len(rows):
            state[rows, j] = np.column_stack([b["centres"], b["vel"]])
            seen[rows, j] = True
    times = (np.arange(f) - T0_FRAME) * FRAME_S
    future = AGENT_TIMES >= -1e-9
    fut, fut_ok = interpolate_segment(state[:, T0_FRAME:], seen[:, T0_FRAME:], times[T0_FRAME:], AGENT_TIMES[future])
    pst, pst_ok = interpolate_segment(state[:, : T0_FRAME + 1], seen[:, : T0_FRAME + 1], times[: T0_FRAME + 1], AGENT_TIMES[~future])
    full = np.concatenate([pst, fut], axis=1)
    valid = np.concatenate([pst_ok, fut_ok], axis=1)
    pose_g, vel_g = full[..., :3], full[..., 3:]
    types = np.array([first[t][0] for t in ids], dtype=object)
    sizes = np.array([first[t][1] for t in ids], dtype=np.float64).reshape(n, 3)
    ego_xy = np.stack([np.interp(AGENT_TIMES, times, poses[:, d]) for d in (0, 1)], axis=1)
    dist = np.linalg.norm(pose_g[..., :2] - ego_xy[None], axis=-1)
    good = np.isfinite(sizes).all(axis=1) & (sizes > 0).all(axis=1)
    for k in np.flatnonzero(~good):
        failures.append(Failure(str(path), f"agent {ids[k]} dropped: size {sizes[k].tolist()} is not positive and finite", token, "anns.gt_boxes"))
    keep = np.flatnonzero(good & (valid & (dist <= radius)).any(axis=1))
    origin = poses[T0_FRAME]
    static = np.isin(types[keep].astype(str), STATIC_TYPES)
    local_pose = np.where(valid[keep][..., None], to_local(pose_g[keep], origin), 0.0)
    local_vel = vectors_to_local(vel_g[keep], float(origin[2]))
    local_vel = np.where(valid[keep][..., None] & ~static[:, None, None], local_vel, 0.0)
    ids_arr = np.empty(len(keep), dtype=object)
    ids_arr[:] = [ids[k] for k in keep]
    return Agents(ids=ids_arr, types=types[keep], sizes=sizes[keep], poses=local_pose, velocities=local_vel, valid=valid[keep].copy()), failures


def _traffic_lights(frames: list[dict], lane_ids: np.ndarray, path: Path, token: str) -> TrafficLights:
    """(L, 9) red flags of the connectors listed in frames 3..11 that are in the scene's map crop."""
    lights = frames[T0_FRAME : T0_FRAME + 9]
    states: dict[str, np.ndarray] = {}
    for j, frame in enumerate(lights):
        for entry in frame["traffic_lights"]:
            try:
                lane, red = entry
            except (TypeError, ValueError):
                raise SourceError(path, f"traffic light entry {entry!r} is not (lane_connector_id, is_red)", scene=token, field="traffic_lights") from None
            states.setdefault(str(int(lane)), np.zeros(9, dtype=bool))[j] = bool(red)
    in_crop = set(str(x) for x in lane_ids)
    keys = sorted(k for k in states if k in in_crop)
    ids = np.empty(len(keys), dtype=object)
    ids[:] = keys
    return TrafficLights(lane_ids=ids, is_red=np.array([states[k] for k in keys], dtype=bool).reshape(len(keys), 9))


def _camera(frame: dict, sensor_root: Path | None) -> Camera | None:
    """The ``CAM_F0`` frame (sensor2ego = lidar2ego @ sensor2lidar), or None when absent or unreadable."""
    cam = (frame.get("cams") or {}).get("CAM_F0")
    if not cam or sensor_root is None:
        return None
    image = sensor_root / str(cam["data_path"])
    try:
        jpeg = image.read_bytes()
        width, height = jpeg_size(jpeg, image)
    except (OSError, SourceError):
        return None
    s2l = np.eye(4)
    s2l[:3, :3] = np.asarray(cam["sensor2lidar_rotation"], dtype=np.float64).reshape(3, 3)
    s2l[:3, 3] = np.asarray(cam["sensor2lidar_translation"], dtype=np.float64).reshape(3)
    l2e = np.asarray(frame.get("lidar2ego", np.eye(4)), dtype=np.float64).reshape(4, 4)
    return Camera(name="CAM_F0", jpeg=jpeg, width=width, height=height,
                  intrinsics=np.asarray(cam["cam_intrinsic"], dtype=np.float64).reshape(3, 3), sensor2ego=l2e @ s2l)


def _footprint(pose: np.ndarray) -> Polygon:
    """The ego box (Pacifica) at rear-axle ``pose`` in the map frame."""
    half_l, half_w = PACIFICA_SIZE[0] / 2, PACIFICA_SIZE[1] / 2
    corners = np.array([[half_l, half_w], [half_l, -half_w], [-half_l, -half_w], [-half_l, half_w]])
    corners[:, 0] += PACIFICA_REAR_AXLE_TO_CENTER
    return Polygon(rotate(corners, pose[2]) + pose[:2])


def build_navsim_scene(frames: list[dict], poses: np.ndarray, boxes: list[dict], path: Path, nmap: NuPlanMap, log_map: MapData,
                       sensor_root: Path | None, map_radius: float, agent_radius: float) -> tuple[Scene, list[Failure]]:
    """The canonical scene of one 14-frame NAVSIM window (``frames[3]`` is t0), given the frames' global ego
    ``poses`` (14, 3) and global boxes (``_frame_boxes``)."""
    current = frames[T0_FRAME]
    token = str(current["token"])
    dyn = []
    for f in frames[: T0_FRAME + 1]:
        d = np.asarray(f["ego_dynamic_state"], dtype=np.float64).reshape(-1)
        if d.shape != (4,) or not np.isfinite(d).all():
            raise SourceError(path, f"ego_dynamic_state {d.tolist()} is not 4 finite numbers", scene=str(f["token"]), field="ego_dynamic_state")
        dyn.append(d)
    dyn = np.array(dyn)
    command = np.asarray(current["driving_command"]).reshape(-1)
    if command.shape != (len(COMMANDS),):
        raise SourceError(path, f"driving_command has shape {command.shape}, expected (4,)", scene=token, field="driving_command")
    origin = poses[T0_FRAME]
    history = to_local(poses[: T0_FRAME + 1], origin)
    history[-1] = 0.0
    ego = EgoState(
        history_poses=history,
        history_velocities=dyn[:, :2].copy(),
        history_accelerations=dyn[:, 2:].copy(),
        future_poses=to_local(poses[T0_FRAME + 1 : T0_FRAME + 9], origin),
        size=PACIFICA_SIZE.copy(),
        command=command.astype(np.int8),
        command_source="log",
        global_pose=origin.copy(),
        rear_axle_to_center=PACIFICA_REAR_AXLE_TO_CENTER,
    )
    agents, failures = window_agents(boxes, poses, path, token, agent_radius)
    local_map = transform_map(crop_map(log_map, origin[:2], map_radius), origin)
    route_g = navsim_route(nmap, [str(x) for x in current["roadblock_ids"]], origin, _footprint(origin))
    if len(route_g.centerline) >= 2:
        centerline = np.concatenate([to_local(route_g.centerline, origin)], axis=0)
        ids = np.empty(len(route_g.lane_ids), dtype=object)
        ids[:] = route_g.lane_ids
        route = Route(lane_ids=ids, centerline=centerline, source="map")
    else:  # no usable route in the log: NAVSIM-style stand-in from the logged future
        path_local = to_local(poses[T0_FRAME:], origin)
        route = build_route(local_map, path_local)
    scene = Scene(
        token=token,
        log_id=str(current["log_name"]),
        source="navsim",
        map_location=str(current["map_location"]),
        timestamp_us=int(current["timestamp"]),
        license=LICENSE,
        ego=ego,
        agents=agents,
        map=local_map,
        route=route,
        traffic_lights=_traffic_lights(frames, local_map.lane_ids, path, token),
        camera=_camera(current, sensor_root),
    )
    return scene, failures


@functools.lru_cache(maxsize=8)
def _budgets(log_dir: str, scene_filter: SceneFilter, limit: int) -> dict[str, int]:
    """Log path -> how many of its scenes fit under ``limit`` (logs in sorted order; NAVSIM's max_scenes)."""
    out: dict[str, int] = {}
    left = limit
    for log in _logs(Path(log_dir), scene_filter):
        if left <= 0:
            break
        try:
            n = len(select_windows(read_log(log), scene_filter))
        except SourceError:
            n = 0
        out[str(log)] = min(n, left)
        left -= out[str(log)]
    return out


def _logs(root: Path, scene_filter: SceneFilter) -> list[Path]:
    return [root / name for name in _log_names((p.name for p in root.glob("*.pkl") if p.is_file()), scene_filter)]


def _log_names(names: Iterable[str], scene_filter: SceneFilter) -> list[str]:
    """The log pickles among file ``names`` (of one folder) that the scene filter keeps, sorted."""
    keep = None if scene_filter.log_names is None else set(scene_filter.log_names)
    return sorted(n for n in names if n.endswith(".pkl") and (keep is None or n[: -len(".pkl")] in keep))


class NavsimAdapter(SourceAdapter):
    """``navsim:<OPENSCENE_DATA_ROOT>/navsim_logs/<split>``: one item per log pickle."""

    name = "navsim"

    def __init__(self) -> None:
        self.options = NavsimOptions()

    def configure(self, config: Any) -> None:
        self.options = NavsimOptions(
            scene_filter=str(getattr(config, "navsim_scene_filter", "") or ""),
            maps_root=str(getattr(config, "navsim_maps_root", "") or ""),
            sensor_root=str(getattr(config, "navsim_sensor_root", "") or ""),
            max_scenes=int(getattr(config, "max_scenes", 0) or 0),
        )
        self._mirrors = Mirrors()

    @functools.cached_property
    def scene_filter(self) -> SceneFilter:
        sf = load_scene_filter(resolve_filter_path(self.options.scene_filter)) if self.options.scene_filter else SceneFilter()
        if sf.num_history_frames != T0_FRAME + 1 or sf.num_future_frames < 8:
            raise ValueError(f"scene filter {self.options.scene_filter!r}: needs 4 history and >= 8 future frames, "
                             f"has {sf.num_history_frames} / {sf.num_future_frames}")
        return sf

    def _limit(self) -> int:
        return self.options.max_scenes or (self.scene_filter.max_scenes or 0)

    def discover(self, root: Path) -> list[Path]:
        logs = _logs(root, self.scene_filter)
        if self._limit():
            budgets = _budgets(str(root), self.scene_filter, self._limit())
            logs = [p for p in logs if budgets.get(str(p), 0) > 0]
        return logs

    def discover_keys(self, keys: list[str], read: Callable[[str], bytes]) -> list[str]:
        if self._limit():
            raise ValueError("navsim: max_scenes (or the scene filter's max_scenes) reads every log at plan time; "
                             "with logs on an object store give a scene filter without it, or a local root")
        return _log_names((k for k in keys if "/" not in k), self.scene_filter)

    def _sensor_key(self, item: str) -> str:
        """Bucket-relative key of the item's sensor folder (``<sensor root>/<log name>``; see :meth:`_sensor_root`)."""
        log = posixpath.basename(item)[: -len(".pkl")]
        if is_uri(self.options.sensor_root):
            return join_key(split_uri(self.options.sensor_root)[1], log)
        split = posixpath.dirname(item)
        return join_key(split, "..", "..", "sensor_blobs", posixpath.basename(split), log)

    def item_objects(self, item: str, mirror: SourceMirror) -> Listing:
        """The log pickle and its ``CAM_F0`` images (below the sensor root's ``<log name>/``); the map of its
        location is pulled when the log has been read (:meth:`_maps_root`)."""
        objects = mirror.files_below(item)
        sensors = self._sensor_key(item)
        if (not self.options.sensor_root or is_uri(self.options.sensor_root)) and not sensors.startswith(".."):
            objects.update(mirror.files_below(sensors))
        return objects

    def _sensor_root(self, log: Path) -> Path | None:
        if is_uri(self.options.sensor_root):
            return self._mirrors(self.options.sensor_root).local(split_uri(self.options.sensor_root)[1])
        if self.options.sensor_root:
            return Path(self.options.sensor_root).expanduser()
        guess = log.parent.parent.parent / "sensor_blobs" / log.parent.name
        return guess if guess.is_dir() else None

    def _maps_root(self, location: str) -> Path:
        """The nuPlan maps folder; one on an object store is mirrored: its version index and ``location``'s map only."""
        uri = self.options.maps_root or os.environ.get("NUPLAN_MAPS_ROOT", "")
        if not is_uri(uri):
            return maps_root(self.options.maps_root)
        mirror = self._mirrors(uri)
        key = split_uri(uri)[1]
        index = join_key(key, f"{MAP_VERSION}.json")
        mirror.pull(mirror.files_below(index))
        gpkg = map_file(mirror.local(key), location)  # reads the version from the mirrored index
        mirror.pull(mirror.files_below(join_key(key, gpkg.relative_to(mirror.local(key)).as_posix())))
        return mirror.local(key)

    def load(self, item: Path) -> Recording:
        raise NotImplementedError("navsim logs are windowed by NAVSIM's rules: use build_scenes")

    def build_scenes(self, item: Path, config: Any) -> tuple[list[Scene], list[Failure]]:
        item = Path(item)
        frames = read_log(item)
        windows = select_windows(frames, self.scene_filter)
        if self._limit():
            windows = windows[: _budgets(str(item.parent), self.scene_filter, self._limit()).get(str(item), 0)]
        mine = part_range(len(windows), config.part, config.parts)
        if not mine:
            return [], []
        location = str(frames[windows[0][0] + T0_FRAME]["map_location"])
        nmap = load_map(self._maps_root(location), location)
        used = np.array([ego_pose(frames[i + T0_FRAME], item)[:2] for i, _ in windows])
        centre = used.mean(axis=0)
        reach = float(np.max(np.linalg.norm(used - centre, axis=1))) + config.map_radius + LOG_MAP_MARGIN_M
        log_map = crop_map(_global_map(nmap), centre, reach)
        sensor_root = self._sensor_root(item)
        scenes, failures = [], []
        num = self.scene_filter.num_frames
        per_frame: dict[int, tuple[np.ndarray, dict, list[Failure]]] = {}  # each frame is in up to 14 windows

        def frame_data(k: int) -> tuple[np.ndarray, dict, list[Failure]]:
            if k not in per_frame:
                pose = ego_pose(frames[k], item)
                per_frame[k] = (pose, *_frame_boxes(frames[k], pose, item, str(frames[k]["token"])))
            return per_frame[k]

        for start, token in windows[mine.start : mine.stop]:
            window = frames[start : start + num]
            if str(window[T0_FRAME]["map_location"]) != location:
                failures.append(Failure(str(item), f"map_location changes within the log ({location!r} -> {window[T0_FRAME]['map_location']!r})", token, "map_location"))
                continue
            try:
                data = [frame_data(start + k) for k in range(num)]
                scene, dropped = build_navsim_scene(window, np.array([d[0] for d in data]), [d[1] for d in data], item, nmap, log_map,
                                                    sensor_root, config.map_radius, config.agent_radius)
            except SourceError as exc:
                failures.append(Failure(exc.source, exc.detail, exc.scene or token, exc.field))
                continue
            scenes.append(scene)
            failures += dropped
        # dropped boxes, once per frame: by the part of the frame's first window (windows are sorted by start)
        owned = windows[mine.start - 1][0] + num if mine.start else 0
        failures += [f for k in sorted(per_frame) if k >= owned for f in per_frame[k][2]]
        return scenes, failures


def _global_map(nmap: NuPlanMap) -> MapData:
    """The whole-location MapData, built once per decoded map."""
    cached = getattr(nmap, "_map_data", None)
    if cached is None:
        cached = nmap.map_data()
        nmap._map_data = cached  # type: ignore[attr-defined]
    return cached
