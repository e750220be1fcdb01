"""NAVSIM / OpenScene fixtures built from the real bundled nuScenes scenes (no NAVSIM data can be downloaded).

``build_navsim_fixture(root)`` writes, below ``root``::

    maps/nuplan-maps-v1.0.json                      all four locations with their real versions
    maps/sg-one-north/9.17.1964/map.gpkg            from nuScenes scene-0061 (singapore-onenorth)
    maps/us-ma-boston/9.12.1817/map.gpkg            from nuScenes scene-1077 (singapore-hollandvillage)
    openscene/navsim_logs/mini/<log>.pkl            one OpenScene log per nuScenes scene
    openscene/sensor_blobs/mini/<log>/CAM_F0/*.jpg  the real nuScenes CAM_FRONT frame (scene-0061 only)

Geometry is real (nuScenes poses, boxes, lanes, lane polygons and drivable area), shifted into a UTM
zone; the containers are synthetic but follow spec navsim-openscene.md §7. What each field rests on:

Map GeoPackage (§5, §7.1) — a valid GPKG 1.3 (``application_id`` 'GPKG', ``gpkg_spatial_ref_sys`` with
the mandatory rows -1 / 0 and EPSG:4326, ``gpkg_contents``, ``gpkg_geometry_columns``; pyogrio reads
it, see tests/test_navsim_maps.py). Every feature table has ``fid INTEGER PRIMARY KEY`` and a
``geom`` blob (GPKG header with envelope + WKB) stored in EPSG:4326 lon/lat: the intended UTM
coordinates are inverse-projected, so the reader's reprojection path runs. ``meta`` (an attributes
table) holds ``projectedCoordSystem`` = the location's UTM EPSG ([T] values of §5.2).

* ``lanes_polygons``: each non-intersection nuScenes lane, ``lane_fid`` = fid; ``lane_group_fid`` = its
  roadblock: the lanes joined by nuScenes left/right neighbour links; ``lane_index`` by lateral order
  (0 = leftmost); ``speed_limit_mps`` synthetic (nuScenes has none: 13.89 m/s = 50 km/h in Singapore,
  11.18 m/s = 25 mph in Boston); boundary fids point to ``boundaries`` rows (centerline offset by
  +-1.75 m, synthetic shape, real position).
* ``lane_connectors``: each nuScenes intersection lane with a lane predecessor and a lane successor
  (others dropped; nuScenes links between two lanes of the same kind are dropped too, so the graph
  alternates lane -> connector -> lane as in nuPlan); endpoints snapped onto the exit lane's last and
  the entry lane's first vertex (invariant 2). ``lane_group_connector_fid``: one roadblock connector per
  (exit roadblock, entry roadblock) pair (invariant 3). Every third connector has a NULL speed limit.
  ``traffic_light_stop_line_fids`` = a synthetic 2 m stop polygon (type 2) at the connector's start.
* ``gen_lane_connectors_scaled_width_polygons``: the nuScenes polygon of the connector lane.
* ``baseline_paths``: the nuScenes centerlines (in travel direction), one row per lane / connector.
* ``lane_groups_polygons`` / ``lane_group_connectors``: unions of their members' polygons.
* ``intersections``: the union of all connector polygons (invariant 5: junctions are drivable only
  through intersections). ``generic_drivable_areas``: the nuScenes drivable-area polygon (real; not
  used by DAC). ``carpark_areas``, ``crosswalks``, ``walkways``, ``road_segments``: present, empty.
* FIDs are distinct across layers (invariant 6): each layer has its own range.

Log pickle (§2, §7.2), protocol ``pickle.HIGHEST_PROTOCOL`` as OpenScene writes it: one 2 Hz frame per
fifth 10 Hz nuScenes step, every key of §2.2 with its type. ``ego2global_translation`` = the real ego
rear-axle position (+ the UTM offset); ``ego2global_rotation`` = w-first quaternion of the real heading
with a small synthetic roll / pitch and a non-unit norm on every third frame (test vector §7.3: only
pyquaternion's yaw formula recovers the heading stored here). ``ego_dynamic_state`` = the real body-frame
velocity / acceleration. ``anns``: the real boxes of that step in the ego frame of the NAVSIM yaw (2-D, so
NAVSIM's inverse is exact; OpenScene uses the 3-D rotation, a centimetre difference at this roll),
heading not wrapped, velocity rotated into the ego frame (lidar = ego in the fixture), ``gt_names`` the
nuPlan class names, ``track_tokens`` = hashed nuScenes instance ids (stable across frames).
``roadblock_ids`` = the roadblocks and roadblock connectors the whole logged ego path follows (lane
map matching of :mod:`fte_pipeline.sources.route`), as nuPlan stores a scene's route.
``driving_command`` = the command our ScenarioNet windowing derives for that step (unknown where no
window exists). ``traffic_lights``: every connector within 60 m of the ego, red when off the route,
not red (yellow) when on it (§7.3: a red off-route and a non-red on-route light).

Facts checked in the reference code (navsim HEAD 0a380a9, fetched for this fixture): windowing and token
(``common/dataloader.py filter_scenes``: ``frames[i:i+num_frames]`` every ``frame_interval``, short
tails and empty ``roadblock_ids`` at the current frame dropped, token of frame ``num_history_frames-1``);
metric-cache interpolation (``metric_caching/metric_cache_processor.py _interpolate_gt_observation`` and
``metric_caching_utils.StateInterpolator``: linear in (x, y, unwrapped heading, vx, vy) at nominal
0.5 s times, ``None`` outside [first, last] sighting, a single sighting repeated at every step, static
objects with zero velocity); route correction, BFS and Dijkstra (``pdm_planner/utils/route_utils.py``,
``graph_search/bfs_roadblock.py``, ``graph_search/dijkstra.py``). Still unverified here (no real file):
the stored CRS / ``projectedCoordSystem`` values, the column names ``fid`` / ``geom``, pickle protocol
and numpy module paths; the reader does not rely on them (see docs/navsim.md).
"""

from __future__ import annotations

import hashlib
import json
import pickle
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from fte_pipeline.geometry.se2 import rotate, yaw_pyquaternion
from fte_pipeline.sources.gpkg import geometry_header, transform
from fte_pipeline.sources.route import match_lanes
from fte_pipeline.sources.scenarionet import ScenarioNetAdapter
from fte_pipeline.sources.windowing import WindowConfig, cut_windows

REPO = Path(__file__).resolve().parents[1]
NUSCENES = REPO / "data" / "sample" / "nuscenes"
SPLIT = "mini"
VERSIONS = {"sg-one-north": "9.17.1964", "us-ma-boston": "9.12.1817", "us-nv-las-vegas-strip": "9.15.1915",
            "us-pa-pittsburgh-hazelwood": "9.17.1937"}
#: nuScenes scene -> (location, UTM EPSG, offset of the nuScenes city frame in that zone (m), lane speed limit m/s).
SCENES = {
    "sd_nuscenes_v1.0-mini_scene-0061.pkl": ("sg-one-north", 32648, (365000.0, 143000.0), 13.89),
    "sd_nuscenes_v1.0-mini_scene-1077.pkl": ("us-ma-boston", 32619, (330000.0, 4690000.0), 11.18),
}
LOG_NAMES = {"sd_nuscenes_v1.0-mini_scene-0061.pkl": "2018.07.24.11.22.45_nusc-0061_00000_00188",
             "sd_nuscenes_v1.0-mini_scene-1077.pkl": "2018.11.21.19.21.35_nusc-1077_00000_00199"}
TIME_BASE_US = 1532402927612460
CAMS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
FID_BASE = {"lanes_polygons": 1000, "lane_connectors": 5000, "lane_groups_polygons": 10000, "lane_group_connectors": 20000,
            "boundaries": 30000, "baseline_paths": 40000, "intersections": 50000, "stop_polygons": 60000,
            "gen_lane_connectors_scaled_width_polygons": 70000, "generic_drivable_areas": 80000}
SNAP_M = 2.0
LIGHT_RADIUS_M = 60.0

WGS84_WKT = ('GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
             'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,'
             'AUTHORITY["EPSG","9122"]],AXIS["Latitude",NORTH],AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]]')

#: layer -> (geometry type or None, [(column, SQL type)]).
SCHEMA: dict[str, tuple[str | None, list[tuple[str, str]]]] = {
    "lanes_polygons": ("POLYGON", [("lane_fid", "INTEGER"), ("lane_group_fid", "INTEGER"), ("lane_index", "INTEGER"),
                                   ("speed_limit_mps", "REAL"), ("left_boundary_fid", "INTEGER"), ("right_boundary_fid", "INTEGER")]),
    "lane_connectors": ("LINESTRING", [("exit_lane_fid", "INTEGER"), ("entry_lane_fid", "INTEGER"), ("lane_group_connector_fid", "INTEGER"),
                                       ("intersection_fid", "INTEGER"), ("speed_limit_mps", "REAL"), ("traffic_light_stop_line_fids", "TEXT")]),
    "gen_lane_connectors_scaled_width_polygons": ("POLYGON", [("lane_connector_fid", "INTEGER"), ("left_boundary_fid", "INTEGER"),
                                                              ("right_boundary_fid", "INTEGER")]),
    "baseline_paths": ("LINESTRING", [("lane_fid", "INTEGER"), ("lane_connector_fid", "INTEGER")]),
    "boundaries": ("LINESTRING", [("boundary_type_fid", "INTEGER")]),
    "lane_groups_polygons": ("POLYGON", []),
    "lane_group_connectors": ("POLYGON", [("from_lane_group_fid", "INTEGER"), ("to_lane_group_fid", "INTEGER"), ("intersection_fid", "INTEGER")]),
    "intersections": ("POLYGON", []),
    "carpark_areas": ("POLYGON", []),
    "crosswalks": ("POLYGON", []),
    "walkways": ("POLYGON", []),
    "stop_polygons": ("POLYGON", [("stop_polygon_type_fid", "INTEGER")]),
    "road_segments": ("POLYGON", []),
    "generic_drivable_areas": ("POLYGON", []),
    "meta": (None, [("key", "TEXT"), ("value", "TEXT")]),
}


def _hex(*parts) -> str:
    return hashlib.sha256("/".join(str(p) for p in parts).encode()).hexdigest()[:16]


def write_gpkg(path: Path, rows: dict[str, list[tuple[int, object, dict]]], omit: tuple[str, ...] = ()) -> None:
    """A GeoPackage with the tables of ``SCHEMA`` (minus ``omit``); geometries are given in EPSG:4326."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    db = sqlite3.connect(path)
    db.execute("PRAGMA application_id = 1196444487")  # 'GPKG'
    db.execute("PRAGMA user_version = 10300")
    db.execute("CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER PRIMARY KEY, organization TEXT NOT NULL, "
               "organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL, description TEXT)")
    db.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?,?,?,?,?,?)", [
        ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", None),
        ("Undefined geographic SRS", 0, "NONE", 0, "undefined", None),
        ("WGS 84 geodetic", 4326, "EPSG", 4326, WGS84_WKT, "longitude/latitude coordinates in decimal degrees on the WGS 84 spheroid"),
    ])
    db.execute("CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL, identifier TEXT UNIQUE, "
               "description TEXT DEFAULT '', last_change DATETIME NOT NULL DEFAULT '2021-01-01T00:00:00.000Z', min_x DOUBLE, min_y DOUBLE, "
               "max_x DOUBLE, max_y DOUBLE, srs_id INTEGER)")
    db.execute("CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, geometry_type_name TEXT NOT NULL, "
               "srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL, CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name))")
    for name, (gtype, columns) in SCHEMA.items():
        if name in omit:
            continue
        cols = ", ".join(f'"{c}" {t}' for c, t in columns)
        geom = ", geom BLOB" if gtype else ""
        db.execute(f'CREATE TABLE "{name}" (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL{geom}{", " + cols if cols else ""})')
        kind = "features" if gtype else "attributes"
        db.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, srs_id) VALUES (?,?,?,?)",
                   (name, kind, name, 4326 if gtype else None))
        if gtype:
            db.execute("INSERT INTO gpkg_geometry_columns VALUES (?,?,?,?,0,0)", (name, "geom", gtype, 4326))
        for fid, geometry, values in rows.get(name, []):
            names = ["fid"] + (["geom"] if gtype else []) + [c for c, _ in columns]
            blob = []
            if gtype:
                env = shapely.bounds(geometry)
                blob = [geometry_header(4326, (env[0], env[2], env[1], env[3])) + shapely.to_wkb(geometry, byte_order=1)]
            vals = [fid] + blob + [values.get(c) for c, _ in columns]
            db.execute(f'INSERT INTO "{name}" ({", ".join(names)}) VALUES ({", ".join("?" * len(names))})', vals)
    db.commit()
    db.close()


def _to_lonlat(geometry, epsg: int):
    return shapely.transform(geometry, lambda xy: transform(xy, epsg, 4326))


def _polygon(geometry) -> Polygon:
    """A single valid polygon: the largest part of a cleaned-up union, slightly grown so it contains its members."""
    geometry = shapely.make_valid(geometry).buffer(0.02)
    parts = [g for g in getattr(geometry, "geoms", [geometry]) if isinstance(g, Polygon)]
    return max(parts, key=lambda g: g.area)


@dataclass
class FixtureMap:
    """The map objects of one location (UTM frame) and the lookups the log writer needs."""

    rows: dict[str, list[tuple[int, object, dict]]]
    lane_object: dict[int, tuple[str, int]]  # nuScenes lane index -> ("lane" | "connector", fid)
    block_of: dict[int, int]  # lane / connector fid -> roadblock / roadblock-connector fid
    connector_lines: dict[int, np.ndarray]  # connector fid -> (n, 2) UTM baseline


def build_map(rec, epsg: int, offset: np.ndarray, speed: float) -> FixtureMap:
    """nuScenes lanes of a recording -> nuPlan map layers (see the module docstring)."""
    m = rec.map
    is_conn = np.asarray(m.lane_is_intersection, dtype=bool)
    lines = [np.asarray(m.lane_centerlines[i], dtype=np.float64) + offset for i in range(m.num_lanes)]
    rings = [np.asarray(m.lane_polygons[i], dtype=np.float64) + offset for i in range(m.num_lanes)]
    ok = np.array([len(r) >= 3 and len(c) >= 2 for r, c in zip(rings, lines)])
    lanes = [i for i in range(m.num_lanes) if ok[i] and not is_conn[i]]
    lane_set = set(lanes)
    # roadblocks: components of same-direction neighbour links among lanes
    parent = {i: i for i in lanes}

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in lanes:
        for j in (int(m.lane_left_neighbors[i]), int(m.lane_right_neighbors[i])):
            if j in lane_set:
                parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for i in lanes:
        groups.setdefault(find(i), []).append(i)
    rows: dict[str, list] = {name: [] for name in SCHEMA}
    fid = dict(FID_BASE)

    def new(layer: str) -> int:
        fid[layer] += 1
        return fid[layer]

    def add(layer: str, f: int, geometry, **values) -> None:
        rows[layer].append((f, None if geometry is None else _to_lonlat(geometry, epsg), values))

    lane_object, block_of, lane_fid_of, group_of = {}, {}, {}, {}
    for members in groups.values():
        g = new("lane_groups_polygons")
        add("lane_groups_polygons", g, _polygon(shapely.union_all(shapely.make_valid([Polygon(rings[i]) for i in members]))))
        ref = lines[members[0]]
        d = ref[-1] - ref[0]
        d = d / max(np.hypot(*d), 1e-9)
        lateral = [float(d[0] * (lines[i].mean(axis=0) - ref[0])[1] - d[1] * (lines[i].mean(axis=0) - ref[0])[0]) for i in members]
        for rank, k in enumerate(np.argsort(-np.array(lateral), kind="stable")):
            i = members[int(k)]
            f = new("lanes_polygons")
            left, right = new("boundaries"), new("boundaries")
            line = LineString(lines[i])
            add("boundaries", left, line.offset_curve(1.75), boundary_type_fid=2)
            add("boundaries", right, line.offset_curve(-1.75), boundary_type_fid=2)
            add("lanes_polygons", f, Polygon(rings[i]), lane_fid=f, lane_group_fid=g, lane_index=rank, speed_limit_mps=speed,
                left_boundary_fid=left, right_boundary_fid=right)
            add("baseline_paths", new("baseline_paths"), line, lane_fid=f, lane_connector_fid=None)
            lane_object[i], block_of[f], lane_fid_of[i], group_of[f] = ("lane", f), g, f, g
    # connectors: intersection lanes between two lanes; one roadblock connector per (from, to) roadblock pair
    pending = []
    for i in range(m.num_lanes):
        if not (ok[i] and is_conn[i]):
            continue
        line = lines[i].copy()
        preds = [j for j in m.lane_predecessors[i] if int(j) in lane_fid_of]
        succs = [j for j in m.lane_successors[i] if int(j) in lane_fid_of]
        if not preds or not succs:
            continue
        a = min(preds, key=lambda j: np.hypot(*(lines[int(j)][-1] - line[0])))
        b = min(succs, key=lambda j: np.hypot(*(lines[int(j)][0] - line[-1])))
        if np.hypot(*(lines[int(a)][-1] - line[0])) > SNAP_M or np.hypot(*(lines[int(b)][0] - line[-1])) > SNAP_M:
            continue
        line[0], line[-1] = lines[int(a)][-1], lines[int(b)][0]
        pending.append((i, line, lane_fid_of[int(a)], lane_fid_of[int(b)]))
    pairs: dict[tuple[int, int], list] = {}
    for item in pending:
        pairs.setdefault((group_of[item[2]], group_of[item[3]]), []).append(item)
    conn_polys = [Polygon(rings[i]) for i, *_ in pending]
    union = shapely.union_all([shapely.make_valid(p).buffer(0.02) for p in conn_polys]) if conn_polys else None
    inter_ids = []
    for part in (getattr(union, "geoms", [union]) if union is not None else []):
        f = new("intersections")
        add("intersections", f, _polygon(part.buffer(0.3)))
        inter_ids.append((f, part))
    connector_lines = {}
    for k, ((frm, to), items) in enumerate(sorted(pairs.items())):
        rc = new("lane_group_connectors")
        poly = _polygon(shapely.union_all(shapely.make_valid([Polygon(rings[i]) for i, *_ in items])))
        inter = next((f for f, part in inter_ids if part.intersects(poly)), None)
        add("lane_group_connectors", rc, poly, from_lane_group_fid=frm, to_lane_group_fid=to, intersection_fid=inter)
        for i, line, exit_fid, entry_fid in items:
            c = new("lane_connectors")
            stop = new("stop_polygons")
            d = line[1] - line[0]
            d = d / max(np.hypot(*d), 1e-9)
            n = np.array([-d[1], d[0]])
            stop_ring = np.array([line[0] - 1.5 * n, line[0] + 1.5 * n, line[0] + 1.5 * n - 2 * d, line[0] - 1.5 * n - 2 * d])
            add("stop_polygons", stop, Polygon(stop_ring), stop_polygon_type_fid=2)
            add("lane_connectors", c, LineString(line), exit_lane_fid=exit_fid, entry_lane_fid=entry_fid, lane_group_connector_fid=rc,
                intersection_fid=inter, speed_limit_mps=None if (c % 3 == 0) else speed, traffic_light_stop_line_fids=str(stop))
            left, right = new("boundaries"), new("boundaries")
            add("boundaries", left, LineString(line).offset_curve(1.75), boundary_type_fid=2)
            add("boundaries", right, LineString(line).offset_curve(-1.75), boundary_type_fid=2)
            add("gen_lane_connectors_scaled_width_polygons", new("gen_lane_connectors_scaled_width_polygons"), Polygon(rings[i]),
                lane_connector_fid=c, left_boundary_fid=left, right_boundary_fid=right)
            add("baseline_paths", new("baseline_paths"), LineString(line), lane_fid=None, lane_connector_fid=c)
            lane_object[i], block_of[c] = ("connector", c), rc
            connector_lines[c] = line
    for a in m.areas_of(5):  # MapLayer.DRIVABLE_AREA
        add("generic_drivable_areas", new("generic_drivable_areas"), _polygon(Polygon(m.area_polygons[int(a)] + offset)))
    rows["meta"] = [(1, None, {"key": "projectedCoordSystem", "value": f"epsg:{epsg}"}), (2, None, {"key": "version", "value": "fixture"})]
    return FixtureMap(rows=rows, lane_object=lane_object, block_of=block_of, connector_lines=connector_lines)


def _quaternion(yaw: float, k: int) -> np.ndarray:
    """w-first quaternion of yaw with a small synthetic roll / pitch (ZYX) and, every third frame, norm 1.002."""
    roll, pitch = 0.02 * np.sin(0.7 * k), 0.015 * np.cos(0.4 * k)
    cy, sy, cp, sp, cr, sr = np.cos(yaw / 2), np.sin(yaw / 2), np.cos(pitch / 2), np.sin(pitch / 2), np.cos(roll / 2), np.sin(roll / 2)
    q = np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])
    return q * (1.002 if k % 3 == 0 else 1.0)


def _route_blocks(rec, fmap: FixtureMap, offset: np.ndarray) -> list[str]:
    """Roadblock / roadblock-connector fids the logged ego path follows, consecutive duplicates removed."""
    path = rec.ego_poses.copy()
    chain, _ = match_lanes(rec.map, path)
    blocks: list[str] = []
    for lane in chain:
        obj = fmap.lane_object.get(int(lane))
        if obj is None:
            continue
        b = str(fmap.block_of[obj[1]])
        if not blocks or blocks[-1] != b:
            blocks.append(b)
    return blocks


def build_log(rec, log_name: str, location: str, fmap: FixtureMap, offset: np.ndarray, camera: bool) -> tuple[list[dict], dict[str, bytes]]:
    """OpenScene frame dicts of a recording (every fifth 10 Hz step) and the image files to write."""
    steps = np.arange(0, rec.num_steps, 5)
    commands = {}
    for scene in cut_windows(rec, WindowConfig(camera_windows=False))[0]:
        commands[int(np.searchsorted(rec.timestamps_us, scene.timestamp_us))] = scene.ego.command.astype(np.int64)
    route = _route_blocks(rec, fmap, offset)
    route_conns = {c for c in fmap.connector_lines if str(fmap.block_of[c]) in set(route)}
    cam = rec.cameras.get(0)
    tokens = [_hex(log_name, int(s)) for s in steps]
    frames, images = [], {}
    scene_token = _hex(log_name, "scene")
    for k, s in enumerate(steps):
        x, y, h = rec.ego_poses[s]
        xy = np.array([x, y]) + offset
        q = _quaternion(float(h), k)
        yaw = float(yaw_pyquaternion(*q))
        valid = np.flatnonzero(rec.track_valid[:, s])
        rel = rotate(rec.track_poses[valid, s, :2] + offset - xy, -yaw)
        box_yaw = rec.track_poses[valid, s, 2] - yaw  # not wrapped, like OpenScene
        vel = rotate(np.nan_to_num(rec.track_velocities[valid, s]), -yaw)
        n = len(valid)
        anns = {
            "gt_boxes": np.column_stack([rel, np.zeros(n), rec.track_sizes[valid], box_yaw]) if n else np.zeros((0, 7)),
            "gt_names": np.array([str(t) for t in rec.track_types[valid]]) if n else np.array([]),
            "gt_velocity_3d": np.column_stack([vel, np.zeros(n)]) if n else np.zeros((0, 3)),
            "instance_tokens": [_hex(log_name, tid, int(s)) for tid in rec.track_ids[valid]],
            "track_tokens": [_hex("track", tid) for tid in rec.track_ids[valid]],
        }
        near = [c for c, line in fmap.connector_lines.items() if np.min(np.hypot(*(line - xy).T)) < LIGHT_RADIUS_M]
        lights = [(int(c), c not in route_conns) for c in sorted(near)]
        cams = {}
        for name in CAMS:
            rel_path = f"{log_name}/{name}/{_hex(log_name, name, int(s))}.jpg"
            s2e = cam.sensor2ego if cam is not None else np.eye(4)
            cams[name] = {"data_path": rel_path, "sensor2lidar_rotation": s2e[:3, :3].copy(), "sensor2lidar_translation": s2e[:3, 3].copy(),
                          "cam_intrinsic": (cam.intrinsics if cam is not None else np.eye(3)).copy(), "distortion": np.zeros(5)}
            if camera and name == "CAM_F0" and cam is not None:
                images[rel_path] = cam.jpeg
        vx, vy = rec.ego_velocities[s]
        ax, ay = rec.ego_accelerations[s]
        can_bus = np.zeros(18)
        can_bus[:3] = [xy[0], xy[1], 0.0]
        can_bus[3:7] = q
        can_bus[7:9] = [ax, ay]
        can_bus[10:12] = [vx, vy]
        e2g = np.eye(4)
        e2g[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        e2g[:2, 3] = xy
        command = commands.get(int(s), np.array([0, 0, 0, 1], dtype=np.int64))
        frames.append({
            "token": tokens[k], "frame_idx": k, "timestamp": int(TIME_BASE_US + rec.timestamps_us[s]), "log_name": log_name,
            "log_token": _hex(log_name, "log"), "scene_name": f"log-0000-{log_name}", "scene_token": scene_token,
            "map_location": location, "roadblock_ids": list(route), "vehicle_name": "nusc-renault-zoe", "can_bus": can_bus,
            "lidar_path": f"{log_name}/MergedPointCloud/{tokens[k]}.pcd", "lidar2ego_translation": np.zeros(3),
            "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0], "ego2global_translation": can_bus[0:3].copy(),
            "ego2global_rotation": can_bus[3:7].copy(), "ego_dynamic_state": [float(vx), float(vy), float(ax), float(ay)],
            "traffic_lights": lights, "driving_command": np.asarray(command, dtype=np.int64), "cams": cams,
            "sample_prev": tokens[k - 1] if k else None, "sample_next": tokens[k + 1] if k + 1 < len(steps) else None,
            "ego2global": e2g, "lidar2ego": np.eye(4), "lidar2global": e2g.copy(), "anns": anns,
        })
    return frames, images


@dataclass
class NavsimFixture:
    root: Path
    maps_root: Path
    log_dir: Path
    sensor_root: Path
    logs: list[Path]


def write_log(path: Path, frames: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))


def build_navsim_fixture(root: Path) -> NavsimFixture:
    """Writes the fixture tree below ``root`` (see the module docstring)."""
    root = Path(root)
    maps_root = root / "maps"
    log_dir = root / "openscene" / "navsim_logs" / SPLIT
    sensor_root = root / "openscene" / "sensor_blobs" / SPLIT
    maps_root.mkdir(parents=True, exist_ok=True)
    (maps_root / "nuplan-maps-v1.0.json").write_text(json.dumps({loc: {"version": v} for loc, v in VERSIONS.items()}, indent=1))
    adapter = ScenarioNetAdapter()
    logs = []
    for name, (location, epsg, offset, speed) in SCENES.items():
        rec = adapter.load(NUSCENES / "scenarionet" / name)
        offset = np.asarray(offset)
        fmap = build_map(rec, epsg, offset, speed)
        write_gpkg(maps_root / location / VERSIONS[location] / "map.gpkg", fmap.rows)
        frames, images = build_log(rec, LOG_NAMES[name], location, fmap, offset, camera=True)
        for rel, data in images.items():
            (sensor_root / rel).parent.mkdir(parents=True, exist_ok=True)
            (sensor_root / rel).write_bytes(data)
        log = log_dir / f"{LOG_NAMES[name]}.pkl"
        write_log(log, frames)
        logs.append(log)
    return NavsimFixture(root=root, maps_root=maps_root, log_dir=log_dir, sensor_root=sensor_root, logs=sorted(logs))

