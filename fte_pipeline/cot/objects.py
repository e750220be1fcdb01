"""Critical objects and conditions of one sample, judged against that sample's swept path.

Frames and units: the NAVSIM ego rear-axle frame at t0, metres, radians, seconds. Agents are read on
their 0.1 s grid from t0 to +5 s (the logged futures; static objects keep their t0 box). Each object
gets path coordinates (:mod:`fte_pipeline.cot.path`): its lateral gap to the swept corridor (the ego
box swept along the trajectory, ``|lateral| <= half width``, ``s`` from the box rear at t0 to the box
front at 4 s) and whether it enters the corridor ahead of the ego.

Rules (each class is "yes" when at least one object or map fact supports it):

* ``conflicting_vehicle``: a vehicle whose box enters the corridor (within ``VEHICLE_MARGIN``) ahead of
  the ego box's rear at the same time step, except a parked vehicle (scenery beside the path) and a
  vehicle following in the corridor behind the ego when first seen (a cut-in from behind does count).
* ``nearby_vehicle``: any other vehicle within ``NEARBY_GAP`` laterally of the corridor at a step of 0-4 s
  where it is not behind the ego box and not more than ``NEARBY_AHEAD`` beyond the path end (vehicles
  that only ever trail the ego do not count); parked vehicles beside the path count here.
* ``door_opening_vehicle``: a parked vehicle within ``DOOR_GAP`` of the corridor (a door opened on it
  would reach the path).
* ``conflicting_pedestrian``: a pedestrian who enters the corridor (within ``PEDESTRIAN_MARGIN``) ahead
  of the ego or crosses the path's centre line inside its extent.
* ``cyclist``: a bicycle that enters or crosses the corridor ahead, or rides within ``CYCLIST_GAP`` of it.
* ``construction``: traffic cones, barriers and construction-zone signs within ``CONSTRUCTION_GAP``
  (same longitudinal window).
* ``road_hazard``: generic static obstacles within ``HAZARD_GAP`` of the corridor (same window).
* ``traffic_element``: a traffic light controls a lane the path drives in, or the swept corridor
  crosses a crosswalk or enters an intersection (lanes flagged as intersection or an intersection area).
* ``weather_condition``, ``emergency_vehicle``, ``animal``, ``special_vehicle``: never "yes" here; the
  canonical scene carries no weather, no vehicle sub-classes and no animals (a VLM teacher may see them).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

from fte_pipeline.cot.path import LaneTrack, SweptPath, box_corners, match_lanes
from fte_pipeline.cot.vocab import CRITICAL_OBJECT_CLASSES
from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, Agents, MapLayer, Scene

#: Lateral margins (metres) added to the corridor half width when testing "enters the corridor".
VEHICLE_MARGIN = 0.3
PEDESTRIAN_MARGIN = 0.8
CYCLIST_MARGIN = 0.5
#: Lateral gaps (metres) between an object's box and the corridor for the "nearby" kinds of classes.
NEARBY_GAP = 3.5
CYCLIST_GAP = 2.0
CONSTRUCTION_GAP = 3.0
HAZARD_GAP = 1.5
DOOR_GAP = 1.0
#: How far beyond the end of the swept path nearby objects still count (metres).
NEARBY_AHEAD = 10.0
#: Half a lane width (metres), for "in the ego's lane".
LANE_HALF_WIDTH = 1.75
#: Speeds (m/s) under which an object counts as standing still.
STATIC_SPEED = 0.5
#: A standing vehicle whose centre is farther than this from every lane centreline is parked (metres).
PARKED_OFF_CENTER = 1.3
#: Vehicles at least this long are called trucks (metres); at least ``LARGE_LENGTH`` long (a bus or an
#: articulated truck, which size alone cannot tell apart), large vehicles.
TRUCK_LENGTH = 6.0
LARGE_LENGTH = 10.0
#: Agent steps examined: t0 .. t0 + 5 s on the 0.1 s grid; the ego path covers the first 41.
HORIZON_STEPS = 51
PATH_STEPS = 41


@dataclass
class SceneObject:
    """One object that supports at least one critical-object class.

    Attributes:
        track_id: the source's track id.
        agent_type: one of ``OBJECT_TYPES``.
        noun: what to call it ("car", "truck", "large vehicle", "pedestrian", "cyclist", "traffic cone", ...).
        classes: the critical-object classes it supports, in ``CRITICAL_OBJECT_CLASSES`` order.
        motion: "parked", "stopped", "static", "same_direction", "oncoming", "crossing" or "walking".
        side: "left", "right" or "center" (inside the corridor) when first observed (normally t0).
        longitudinal: "ahead", "alongside" or "behind" the ego box at that time, or "beyond" the end of the swept path.
        in_ego_lane: at t0 it is ahead of the ego within half a lane of the ego's starting lane centreline
            (of the ego's heading line when no lane matched).
        conflict: it enters the swept corridor ahead of the ego.
        gap: metres between its box and the corridor at the closest approach (0 inside it).
        distance: metres along the path from the ego front at t0 to the object when first observed.
        speed: its median speed over the observed future, m/s.
        rank: importance for the explanation (higher first).
    """

    track_id: str
    agent_type: str
    noun: str
    classes: tuple[str, ...]
    motion: str
    side: str
    longitudinal: str
    in_ego_lane: bool
    conflict: bool
    gap: float
    distance: float
    speed: float
    rank: float


@dataclass
class MapFacts:
    """Map conditions along the path.

    Attributes:
        lanes: the lanes matched along the path.
        light_state: "red", "turning_red", "green" for a traffic light on a path lane, else None.
        crosswalk_distance: metres from the ego front to the first crosswalk the corridor crosses, or None.
        intersection_distance: metres from the ego front to where the corridor enters an intersection
            (0 if it starts inside one), or None.
    """

    lanes: LaneTrack
    light_state: str | None = None
    crosswalk_distance: float | None = None
    intersection_distance: float | None = None


@dataclass
class CriticalFacts:
    """Everything the rules backend knows about one sample.

    Attributes:
        flags: class -> True/False for all 12 classes, in order.
        objects: supporting objects, most important first.
        map: map conditions along the path.
        path: the swept path.
    """

    flags: dict[str, bool]
    objects: list[SceneObject] = field(default_factory=list)
    map: MapFacts | None = None
    path: SweptPath | None = None


def vehicle_noun(length: float) -> str:
    """"large vehicle", "truck" or "car" by box length in metres."""
    return "large vehicle" if length >= LARGE_LENGTH else "truck" if length >= TRUCK_LENGTH else "car"


_STATIC_NOUNS = {"traffic_cone": "traffic cone", "barrier": "barrier", "czone_sign": "construction sign", "generic_object": "obstacle"}


def _lane_center_distance(scene: Scene, xy: np.ndarray) -> np.ndarray:
    """(N,) metres from each (N, 2) point to the nearest lane centreline point of the crop (inf if none)."""
    pts = scene.map.lane_centerlines.values
    if len(pts) == 0 or len(xy) == 0:
        return np.full(len(xy), np.inf)
    d = np.linalg.norm(xy[:, None, :] - pts[None, :, :], axis=-1)
    return d.min(axis=1)


def _start_lane_offset(scene: Scene, path: SweptPath, xy: np.ndarray) -> np.ndarray:
    """(N,) metres from each (N, 2) point to the ego's starting lane centreline, or to the x axis without one."""
    lanes = match_lanes(scene.map, path.poses[:1])
    if lanes.lane_at_time[0] < 0:
        return np.abs(xy[:, 1])
    line = scene.map.lane_centerlines[int(lanes.lane_at_time[0])]
    if len(line) < 2:
        return np.linalg.norm(xy[:, None] - line[None], axis=-1).min(axis=1)
    a, b = line[:-1], line[1:]
    ab = b - a
    u = np.clip(np.einsum("nkd,kd->nk", xy[:, None] - a[None], ab) / np.maximum(np.einsum("kd,kd->k", ab, ab), 1e-12), 0, 1)
    foot = a[None] + u[..., None] * ab[None]
    return np.linalg.norm(xy[:, None] - foot, axis=-1).min(axis=1)


def _map_facts(scene: Scene, path: SweptPath) -> MapFacts:
    lanes = match_lanes(scene.map, path.poses)
    facts = MapFacts(lanes)
    front = path.half_length
    # traffic light on a lane the path drives in
    if len(scene.traffic_lights.lane_ids) and lanes.sequence:
        path_lane_ids = {str(scene.map.lane_ids[i]) for i in lanes.sequence}
        rows = [k for k, lid in enumerate(scene.traffic_lights.lane_ids) if str(lid) in path_lane_ids]
        if rows:
            red = scene.traffic_lights.is_red[rows]
            facts.light_state = "red" if red[:, 0].any() else "turning_red" if red.any() else "green"
    # corridor polygons, one box per path step
    corners = box_corners(path.centers, path.poses[:, 2], np.full(len(path.centers), 2 * path.half_length), np.full(len(path.centers), 2 * path.half_width))
    boxes = shapely.polygons(corners)
    for layer, attr in ((MapLayer.CROSSWALK, "crosswalk_distance"), (MapLayer.INTERSECTION, "intersection_distance")):
        idx = scene.map.areas_of(layer)
        if len(idx) == 0:
            continue
        areas = [shapely.make_valid(shapely.Polygon(ring)) for ring in (scene.map.area_polygons[int(i)] for i in idx) if len(ring) >= 3]
        if len(areas) == 0:
            continue
        union = shapely.union_all(areas)
        hit = np.flatnonzero(shapely.intersects(boxes, union))
        if len(hit):
            setattr(facts, attr, max(0.0, float(path.s_at_time[hit[0]]) - front) if hit[0] > 0 else 0.0)
    if facts.intersection_distance is None and lanes.sequence:
        inter = scene.map.lane_is_intersection[np.maximum(lanes.lane_at_time, 0)] & (lanes.lane_at_time >= 0)
        hit = np.flatnonzero(inter)
        if len(hit):
            facts.intersection_distance = max(0.0, float(path.s_at_time[hit[0]]) - front) if hit[0] > 0 else 0.0
    return facts


def analyse(scene: Scene, poses: np.ndarray) -> CriticalFacts:
    """Critical-object classes, supporting objects and map facts for trajectory ``poses`` (8, 3) of ``scene``."""
    path = SweptPath.of_scene(scene, poses)
    map_facts = _map_facts(scene, path)
    objects = _objects(scene, path)
    flags = {name: False for name in CRITICAL_OBJECT_CLASSES}
    for obj in objects:
        for name in obj.classes:
            flags[name] = True
    if map_facts.light_state is not None or map_facts.crosswalk_distance is not None or map_facts.intersection_distance is not None:
        flags["traffic_element"] = True
    objects.sort(key=lambda o: (-o.rank, o.distance, o.track_id))
    return CriticalFacts(flags, objects, map_facts, path)


def _near_path(scene: Scene, path: SweptPath, steps: slice) -> Agents:
    """The agents that come within reach of any rule (a cheap centre-to-path distance test), before the box tests."""
    agents = scene.agents
    if len(agents) == 0:
        return agents
    xy, valid = agents.poses[:, steps, :2], agents.valid[:, steps]
    static = np.isin(np.asarray(agents.types).astype(str), list(_STATIC_NOUNS))
    valid = valid | (static[:, None] & valid.any(axis=1, keepdims=True))
    d = np.linalg.norm(xy[:, :, None, :] - path.centers[None, None, :, :], axis=-1).min(axis=2)  # (N, T)
    reach = max(path.half_length + NEARBY_AHEAD, path.half_width + NEARBY_GAP) + 0.5 * np.linalg.norm(agents.sizes[:, :2], axis=1) + 2.0
    near = (np.where(valid, d, np.inf) <= reach[:, None]).any(axis=1)
    if static.any():  # a held static box (observed late) is tested at its first observed position
        first = np.argmax(agents.valid[:, steps], axis=1)
        d0 = np.linalg.norm(xy[np.arange(len(agents)), first][:, None, :] - path.centers[None], axis=-1).min(axis=1)
        near |= static & agents.valid[:, steps].any(axis=1) & (d0 <= reach)
    return agents.select(np.flatnonzero(near))


def _objects(scene: Scene, path: SweptPath) -> list[SceneObject]:
    steps = slice(AGENT_T0_INDEX, AGENT_T0_INDEX + HORIZON_STEPS)
    agents = _near_path(scene, path, steps)
    if len(agents) == 0:
        return []
    types = np.asarray(agents.types).astype(str)
    poses = agents.poses[:, steps].copy()
    valid = agents.valid[:, steps].copy()
    static_type = np.isin(types, list(_STATIC_NOUNS))
    # static objects observed only at some steps: hold their first observed box over the horizon
    for i in np.flatnonzero(static_type & valid.any(axis=1)):
        first = int(np.argmax(valid[i]))
        poses[i] = poses[i, first]
        valid[i] = True
    n, t = valid.shape
    center = path.project(poses[..., :2])
    # box extents along / across the path at each centre (the path is locally straight at box scale)
    rel = poses[..., 2] - center.heading
    half_l, half_w = 0.5 * agents.sizes[:, None, 0], 0.5 * agents.sizes[:, None, 1]
    ext_lat = half_l * np.abs(np.sin(rel)) + half_w * np.abs(np.cos(rel))
    ext_s = half_l * np.abs(np.cos(rel)) + half_w * np.abs(np.sin(rel))
    lat_lo, lat_hi = center.lateral - ext_lat, center.lateral + ext_lat
    s_lo, s_hi = center.s - ext_s, center.s + ext_s
    hw, hl = path.half_width, path.half_length
    gap = np.maximum(0.0, np.maximum(lat_lo - hw, -hw - lat_hi))  # (N, T) lateral gap to the corridor
    within_s = (s_hi >= -hl) & (s_lo <= path.length + hl)
    ego_s = np.concatenate([path.s_at_time, np.full(t - PATH_STEPS, path.s_at_time[-1])])[None, :t]
    ahead = s_hi > ego_s - hl
    speed_all = np.linalg.norm(agents.velocities[:, steps], axis=-1)
    speed = np.array([float(np.median(speed_all[i][valid[i]])) if valid[i].any() else 0.0 for i in range(n)])
    max_speed = np.array([float(speed_all[i][valid[i]].max()) if valid[i].any() else 0.0 for i in range(n)])
    static = max_speed < STATIC_SPEED
    first = np.argmax(valid, axis=1)
    first_xy = poses[np.arange(n), first, :2]
    lane_dist = _lane_center_distance(scene, first_xy)
    ego_lane_offset = _start_lane_offset(scene, path, first_xy)
    out: list[SceneObject] = []
    # "near" steps: not behind the ego box at that time and not past the path end + NEARBY_AHEAD
    near_s = ahead & (s_lo <= path.length + hl + NEARBY_AHEAD)
    for i in np.flatnonzero(valid.any(axis=1)):
        kind = str(types[i])
        v = valid[i]
        f = int(np.argmax(v))  # first observed step (t0 for almost every object)
        g = np.where(v, gap[i], np.inf)
        g_path = g.copy()
        g_path[PATH_STEPS:] = np.inf
        classes: list[str] = []
        parked = kind == "vehicle" and bool(static[i]) and (scene.map.num_lanes == 0 or lane_dist[i] > PARKED_OFF_CENTER)
        if kind == "vehicle":
            enters = bool(np.any(v & (gap[i] <= VEHICLE_MARGIN) & within_s[i] & ahead[i]))
            following = bool(s_hi[i, f] < ego_s[0, f] - hl and gap[i, f] <= VEHICLE_MARGIN)
            conflict = enters and not parked and not following
            near = bool(np.any((g_path <= NEARBY_GAP) & near_s[i]))
            if conflict:
                classes.append("conflicting_vehicle")
            elif near:
                classes.append("nearby_vehicle")
            if parked and bool(np.any((g_path <= DOOR_GAP) & within_s[i])):
                classes.append("door_opening_vehicle")
        elif kind == "pedestrian":
            lat_c = center.lateral[i][v & within_s[i] & ahead[i]]
            crosses = len(lat_c) > 1 and lat_c.min() < 0 < lat_c.max()
            enters = bool(np.any(v & (gap[i] <= PEDESTRIAN_MARGIN) & within_s[i] & ahead[i]))
            conflict = enters or crosses
            if conflict:
                classes.append("conflicting_pedestrian")
        elif kind == "bicycle":
            enters = bool(np.any(v & (gap[i] <= CYCLIST_MARGIN) & within_s[i] & ahead[i]))
            conflict = enters
            if enters or bool(np.any((g_path <= CYCLIST_GAP) & near_s[i])):
                classes.append("cyclist")
        else:
            conflict = bool(np.any(v & (gap[i] <= 0.0) & within_s[i]))
            limit = HAZARD_GAP if kind == "generic_object" else CONSTRUCTION_GAP
            if bool(np.any((g <= limit) & near_s[i])):
                classes.append("road_hazard" if kind == "generic_object" else "construction")
        if not classes:
            continue
        k = int(np.argmin(np.where(near_s[i], g, np.inf)))
        out.append(
            SceneObject(
                track_id=str(agents.ids[i]),
                agent_type=kind,
                noun=_noun(kind, float(agents.sizes[i, 0])),
                classes=tuple(c for c in CRITICAL_OBJECT_CLASSES if c in classes),
                motion=_motion(kind, parked, bool(static[i]), agents.velocities[i, steps][v], center.heading[i][v], center.lateral[i][v]),
                side="center" if gap[i, f] <= 0.0 else "left" if center.lateral[i, f] > 0 else "right",
                longitudinal=_longitudinal(float(s_lo[i, f]), float(s_hi[i, f]), float(ego_s[0, f]), hl, path.length),
                in_ego_lane=bool(poses[i, f, 0] > 0 and ego_lane_offset[i] < LANE_HALF_WIDTH),
                conflict=conflict,
                gap=float(gap[i, k]),
                distance=max(0.0, float(s_lo[i, f]) - float(ego_s[0, f]) - hl),
                speed=float(speed[i]),
                rank=(100.0 if conflict else 0.0) + 10.0 * len(classes) - float(gap[i, k]) - 0.05 * max(0.0, float(s_lo[i, k]))
                - (20.0 if float(s_hi[i, f]) < float(ego_s[0, f]) - hl else 0.0),
            )
        )
    return out


def _noun(kind: str, length: float) -> str:
    if kind == "vehicle":
        return vehicle_noun(length)
    return {"pedestrian": "pedestrian", "bicycle": "cyclist"}.get(kind) or _STATIC_NOUNS[kind]


def _motion(kind: str, parked: bool, static: bool, vel: np.ndarray, path_heading: np.ndarray, lateral: np.ndarray) -> str:
    """The object's motion word from its (k, 2) observed velocities, path headings and lateral offsets."""
    if kind not in ("vehicle", "pedestrian", "bicycle"):
        return "static"
    if parked:
        return "parked"
    if static:
        return "stopped"
    moving = np.linalg.norm(vel, axis=-1) >= STATIC_SPEED
    rel = wrap_angle(np.arctan2(vel[moving, 1], vel[moving, 0]) - path_heading[moving])
    mean_rel = float(np.arctan2(np.sin(rel).mean(), np.cos(rel).mean())) if len(rel) else 0.0
    crosses = len(lateral) > 1 and lateral.min() < 0 < lateral.max()
    if abs(mean_rel) < np.pi / 4 and not (kind == "pedestrian" and crosses):
        return "same_direction" if kind != "pedestrian" else "walking"
    if abs(mean_rel) > 3 * np.pi / 4 and not crosses:
        return "oncoming" if kind != "pedestrian" else "walking"
    return "crossing"


def _longitudinal(s_lo: float, s_hi: float, ego_s: float, hl: float, path_end: float) -> str:
    if s_hi < ego_s - hl:
        return "behind"
    if s_lo > path_end + hl:
        return "beyond"
    return "ahead" if s_lo > ego_s + hl else "alongside"
