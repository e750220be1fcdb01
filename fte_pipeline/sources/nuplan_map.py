"""nuPlan map GeoPackages (``nuplan-maps-v1.0/<location>/<version>/map.gpkg``) without nuplan-devkit.

Reads the vector layers NAVSIM's scorer and PDM planner use (spec navsim-openscene.md §5), reprojects
them from the stored CRS (read per layer from ``gpkg_geometry_columns``) into the location's projected
CRS (the ``projectedCoordSystem`` row of the ``meta`` table), and keeps them as a :class:`NuPlanMap`:

* lanes (``lanes_polygons`` + their ``baseline_paths`` row) and lane connectors (``lane_connectors``,
  polygon from ``gen_lane_connectors_scaled_width_polygons``, baseline from ``baseline_paths``), with
  speed limits (m/s, NaN if NULL) and the topology (connector: exit lane -> connector -> entry lane);
* roadblocks (``lane_groups_polygons``) and roadblock connectors (``lane_group_connectors``) with their
  interior lanes and the roadblock graph, the input of the route (:mod:`fte_pipeline.sources.nuplan_route`);
* intersections, car parks, crosswalks, stop polygons, boundaries.

Ids are ``str(FID)`` of each object's own layer, as in the devkit. :meth:`NuPlanMap.map_data` gives the
canonical global-frame :class:`MapData` (lanes and connectors as lanes; ROADBLOCK, INTERSECTION,
CARPARK_AREA polygons as the drivable areas PDM's DAC uses, §5.8; crosswalks), and :func:`load_map`
decodes a location once per process, keeping at most ``MAX_CACHED_MAPS`` maps (least recently used go).
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from fte_pipeline.scene.datatypes import MapData, MapLayer
from fte_pipeline.sources.base import SourceError
from fte_pipeline.sources.gpkg import GeoPackage, Layer, parse_epsg, transform
from fte_pipeline.sources.map_ops import build_map, polygon_rings

MAP_VERSION = "nuplan-maps-v1.0"
MAP_LOCATIONS = ("sg-one-north", "us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")
#: maps kept decoded per process (navtrain covers the four locations).
MAX_CACHED_MAPS = 4

#: layer -> the columns read from it (all must exist).
LAYER_COLUMNS: dict[str, tuple[str, ...]] = {
    "lanes_polygons": ("lane_fid", "lane_group_fid", "lane_index", "speed_limit_mps", "left_boundary_fid", "right_boundary_fid"),
    "lane_connectors": ("exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps", "traffic_light_stop_line_fids"),
    "gen_lane_connectors_scaled_width_polygons": ("lane_connector_fid",),
    "baseline_paths": ("lane_fid", "lane_connector_fid"),
    "lane_groups_polygons": (),
    "lane_group_connectors": ("from_lane_group_fid", "to_lane_group_fid"),
    "intersections": (),
    "carpark_areas": (),
    "crosswalks": (),
    "stop_polygons": ("stop_polygon_type_fid",),
    "boundaries": (),
}


@dataclass
class NuPlanMap:
    """One location's vector map in its projected CRS (metres).

    Lanes and connectors share one index space of M "lane objects" (lanes first):
        lane_ids (M,) str FIDs; is_connector (M,) bool; roadblock_ids (M,) str parent roadblock /
        roadblock-connector FID; lane_index (M,) int (-1 for connectors); speed_limits (M,) m/s, NaN
        unknown; baselines / polygons: lists of (n, 2) arrays; successors / predecessors: lists of
        index lists.
    Roadblocks and roadblock connectors share one list of R "roadblock objects":
        block_ids (R,) str; block_is_connector (R,) bool; block_polygons: list of shapely polygons;
        block_lanes: list of lane-object index arrays; block_successors / block_predecessors: lists of
        block index lists.
    Areas: list of (id, MapLayer, shapely geometry) for intersections, car parks, crosswalks.
    """

    location: str
    path: str
    epsg: int
    lane_ids: np.ndarray
    is_connector: np.ndarray
    roadblock_ids: np.ndarray
    lane_index: np.ndarray
    speed_limits: np.ndarray
    baselines: list[np.ndarray]
    polygons: list[np.ndarray]
    successors: list[list[int]]
    predecessors: list[list[int]]
    block_ids: np.ndarray
    block_is_connector: np.ndarray
    block_polygons: np.ndarray
    block_lanes: list[np.ndarray]
    block_successors: list[list[int]]
    block_predecessors: list[list[int]]
    areas: list[tuple[str, MapLayer, object]]
    stop_polygons: dict[str, object]
    traffic_light_stop_lines: dict[str, list[str]]

    def lane_lookup(self) -> dict[str, int]:
        return {str(x): i for i, x in enumerate(self.lane_ids)}

    def block_lookup(self) -> dict[str, int]:
        """Roadblock id -> index; a roadblock FID wins over an equal roadblock-connector FID (NAVSIM tries ROADBLOCK first)."""
        out: dict[str, int] = {}
        for i, x in enumerate(self.block_ids):
            out.setdefault(str(x), i)
        return out

    def map_data(self) -> MapData:
        """The whole map as a global-frame :class:`MapData` (crop it per log / scene)."""
        m = len(self.lane_ids)
        left = np.full(m, None, dtype=object)
        right = np.full(m, None, dtype=object)
        lanes = np.flatnonzero(~self.is_connector)
        by_slot = {(self.roadblock_ids[i], int(self.lane_index[i])): self.lane_ids[i] for i in lanes}
        for i in lanes:  # same roadblock, lane_index -1 (left) / +1 (right)
            left[i] = by_slot.get((self.roadblock_ids[i], int(self.lane_index[i]) - 1))
            right[i] = by_slot.get((self.roadblock_ids[i], int(self.lane_index[i]) + 1))
        areas = []
        for k in np.flatnonzero(~self.block_is_connector):
            areas += [(str(self.block_ids[k]), MapLayer.ROADBLOCK, shell, holes) for shell, holes in polygon_rings(self.block_polygons[k])]
        for area_id, layer, geometry in self.areas:
            areas += [(area_id, layer, shell, holes) for shell, holes in polygon_rings(geometry)]
        ids = [str(x) for x in self.lane_ids]
        return build_map(
            lane_ids=ids,
            centerlines=self.baselines,
            polygons=self.polygons,
            is_intersection=list(self.is_connector),
            lane_types=["VEHICLE"] * m,
            left_marks=["UNKNOWN"] * m,
            right_marks=["UNKNOWN"] * m,
            successors=[[ids[j] for j in s] for s in self.successors],
            predecessors=[[ids[j] for j in p] for p in self.predecessors],
            left_neighbors=list(left),
            right_neighbors=list(right),
            areas=areas,
            add_intersections=False,
            speed_limits=list(self.speed_limits),
        )


def _int_ids(layer: Layer, column: str, path: Path, name: str) -> np.ndarray:
    """(n,) int64 foreign keys of ``column``; a NULL or non-integer value raises naming the row."""
    values = layer.columns[column]
    out = np.empty(len(values), dtype=np.int64)
    for k, v in enumerate(values):
        try:
            if v is None or float(v) != int(float(v)):
                raise ValueError
            out[k] = int(float(v))
        except (TypeError, ValueError):
            raise SourceError(path, f"row fid={layer.fids[k]} has {v!r}, expected an integer FID", field=f"{name}.{column}") from None
    return out


def _speeds(values: np.ndarray) -> np.ndarray:
    out = np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)
    out[~(out > 0)] = np.nan
    return out


def _project(layer: Layer, target: int, path: Path, name: str) -> np.ndarray:
    """The layer's geometries reprojected into ``target`` (EPSG)."""
    if any(g is None for g in layer.geometries):
        bad = int(layer.fids[[g is None for g in layer.geometries].index(True)])
        raise SourceError(path, f"row fid={bad} has an empty geometry", field=f"{name}.geometry")
    try:
        return shapely.transform(layer.geometries, lambda xy: transform(xy, int(layer.epsg), target))
    except ValueError as exc:
        raise SourceError(path, str(exc), field=f"{name}.srs_id") from None


def _line_xy(geometry, path: Path, where: str) -> np.ndarray:
    if geometry.geom_type == "MultiLineString" and len(geometry.geoms) == 1:
        geometry = geometry.geoms[0]
    if geometry.geom_type != "LineString":
        raise SourceError(path, f"expected a LineString, got {geometry.geom_type}", field=where)
    xy = np.asarray(geometry.coords, dtype=np.float64)[:, :2]
    if len(xy) < 2 or np.sum(np.hypot(*np.diff(xy, axis=0).T)) <= 0:
        raise SourceError(path, "baseline path has zero length", field=where)
    return xy


def _shell(geometry) -> np.ndarray:
    rings = polygon_rings(geometry)
    return rings[0][0] if rings else np.zeros((0, 2))


def read_map(path: str | Path, location: str) -> NuPlanMap:
    """Decodes ``map.gpkg`` of ``location``; raises :class:`SourceError` naming the file and layer.column."""
    path = Path(path)
    gpkg = GeoPackage(path)
    try:
        meta = gpkg.read("meta", ("key", "value"))
        crs = {str(k): str(v) for k, v in zip(meta.columns["key"], meta.columns["value"])}.get("projectedCoordSystem")
        target = parse_epsg(crs) if crs else None
        if target is None:
            raise SourceError(path, f"meta has no EPSG 'projectedCoordSystem' row (got {crs!r})", field="meta.projectedCoordSystem")
        layers = {name: gpkg.read(name, cols) for name, cols in LAYER_COLUMNS.items()}
    finally:
        gpkg.close()
    geo = {name: _project(layer, target, path, name) for name, layer in layers.items()}

    lanes, conns = layers["lanes_polygons"], layers["lane_connectors"]
    lane_fid = _int_ids(lanes, "lane_fid", path, "lanes_polygons")
    if np.any(lane_fid != lanes.fids):
        raise SourceError(path, "lane_fid must equal the feature id (nuplan-devkit reads lanes by FID)", field="lanes_polygons.lane_fid")
    shared = np.intersect1d(lanes.fids, conns.fids)
    if len(shared):
        raise SourceError(path, f"FID {int(shared[0])} is both a lane and a lane connector; ids would collide", field="lane_connectors.fid")
    ids = np.concatenate([lanes.fids, conns.fids])
    index = {int(f): i for i, f in enumerate(ids)}
    n_lanes, m = len(lanes.fids), len(ids)

    baselines: list[np.ndarray | None] = [None] * m
    bp = layers["baseline_paths"]
    for k, (lf, cf) in enumerate(zip(bp.columns["lane_fid"], bp.columns["lane_connector_fid"])):
        owner = lf if lf is not None else cf
        i = index.get(int(owner)) if owner is not None else None
        if i is None or (lf is not None) == (i >= n_lanes):
            continue
        if baselines[i] is not None:
            raise SourceError(path, f"two baseline paths for lane object {ids[i]}", field="baseline_paths.lane_fid")
        baselines[i] = _line_xy(geo["baseline_paths"][k], path, f"baseline_paths[fid={bp.fids[k]}]")
    polygons: list[np.ndarray | None] = [_shell(g) for g in geo["lanes_polygons"]] + [None] * len(conns.fids)
    cp = layers["gen_lane_connectors_scaled_width_polygons"]
    for k, cf in enumerate(_int_ids(cp, "lane_connector_fid", path, "gen_lane_connectors_scaled_width_polygons")):
        i = index.get(int(cf))
        if i is not None and i >= n_lanes:
            if polygons[i] is not None:
                raise SourceError(path, f"two polygons for lane connector {cf}", field="gen_lane_connectors_scaled_width_polygons.lane_connector_fid")
            polygons[i] = _shell(geo["gen_lane_connectors_scaled_width_polygons"][k])
    for i in range(m):
        if baselines[i] is None:
            raise SourceError(path, f"lane object {ids[i]} has no baseline path", field="baseline_paths.lane_fid" if i < n_lanes else "baseline_paths.lane_connector_fid")
        if polygons[i] is None:
            raise SourceError(path, f"lane connector {ids[i]} has no polygon", field="gen_lane_connectors_scaled_width_polygons.lane_connector_fid")

    exit_lane = _int_ids(conns, "exit_lane_fid", path, "lane_connectors")
    entry_lane = _int_ids(conns, "entry_lane_fid", path, "lane_connectors")
    successors: list[list[int]] = [[] for _ in range(m)]
    predecessors: list[list[int]] = [[] for _ in range(m)]
    for k, (a, b) in enumerate(zip(exit_lane, entry_lane)):
        c = n_lanes + k
        for lane, field in ((a, "exit_lane_fid"), (b, "entry_lane_fid")):
            if index.get(int(lane), m) >= n_lanes:
                raise SourceError(path, f"connector {conns.fids[k]} references unknown lane {lane}", field=f"lane_connectors.{field}")
        successors[index[int(a)]].append(c)
        predecessors[c].append(index[int(a)])
        successors[c].append(index[int(b)])
        predecessors[index[int(b)]].append(c)

    groups, group_conns = layers["lane_groups_polygons"], layers["lane_group_connectors"]
    parent = np.concatenate([
        _int_ids(lanes, "lane_group_fid", path, "lanes_polygons"),
        _int_ids(conns, "lane_group_connector_fid", path, "lane_connectors"),
    ])
    block_fids = np.concatenate([groups.fids, group_conns.fids])
    block_is_conn = np.r_[np.zeros(len(groups.fids), bool), np.ones(len(group_conns.fids), bool)]
    block_index = {(bool(c), int(f)): i for i, (f, c) in enumerate(zip(block_fids, block_is_conn))}
    is_conn = np.r_[np.zeros(n_lanes, bool), np.ones(len(conns.fids), bool)]
    members: list[list[int]] = [[] for _ in block_fids]
    for i in range(m):
        b = block_index.get((bool(is_conn[i]), int(parent[i])))
        if b is None:
            where = "lane_connectors.lane_group_connector_fid" if is_conn[i] else "lanes_polygons.lane_group_fid"
            raise SourceError(path, f"lane object {ids[i]} references unknown roadblock {parent[i]}", field=where)
        members[b].append(i)
    frm = _int_ids(group_conns, "from_lane_group_fid", path, "lane_group_connectors")
    to = _int_ids(group_conns, "to_lane_group_fid", path, "lane_group_connectors")
    b_succ: list[list[int]] = [[] for _ in block_fids]
    b_pred: list[list[int]] = [[] for _ in block_fids]
    for k, (a, b) in enumerate(zip(frm, to)):
        rc = len(groups.fids) + k
        for g, field in ((a, "from_lane_group_fid"), (b, "to_lane_group_fid")):
            if (False, int(g)) not in block_index:
                raise SourceError(path, f"roadblock connector {group_conns.fids[k]} references unknown roadblock {g}", field=f"lane_group_connectors.{field}")
        b_succ[block_index[(False, int(a))]].append(rc)
        b_pred[rc].append(block_index[(False, int(a))])
        b_succ[rc].append(block_index[(False, int(b))])
        b_pred[block_index[(False, int(b))]].append(rc)

    lane_index = np.full(m, -1, dtype=np.int64)
    lane_index[:n_lanes] = _int_ids(lanes, "lane_index", path, "lanes_polygons")
    stops = layers["stop_polygons"]
    stop_ids = {str(f): g for f, g in zip(stops.fids, geo["stop_polygons"])}
    lights = {}
    for f, text in zip(conns.fids, conns.columns["traffic_light_stop_line_fids"]):
        fids = [t.strip() for t in str(text or "").split(",") if t.strip()]
        lights[str(f)] = [t for t in fids if t in stop_ids]
    areas = [(str(f), layer, g) for name, layer in (("intersections", MapLayer.INTERSECTION), ("carpark_areas", MapLayer.CARPARK_AREA),
                                                    ("crosswalks", MapLayer.CROSSWALK))
             for f, g in zip(layers[name].fids, geo[name])]
    return NuPlanMap(
        location=location,
        path=str(path),
        epsg=int(target),
        lane_ids=np.array([str(x) for x in ids], dtype=object),
        is_connector=is_conn,
        roadblock_ids=np.array([str(x) for x in parent], dtype=object),
        lane_index=lane_index,
        speed_limits=np.concatenate([_speeds(lanes.columns["speed_limit_mps"]), _speeds(conns.columns["speed_limit_mps"])]),
        baselines=baselines,  # type: ignore[arg-type]
        polygons=polygons,  # type: ignore[arg-type]
        successors=successors,
        predecessors=predecessors,
        block_ids=np.array([str(x) for x in block_fids], dtype=object),
        block_is_connector=block_is_conn,
        block_polygons=np.concatenate([geo["lane_groups_polygons"], geo["lane_group_connectors"]]),
        block_lanes=[np.array(x, dtype=np.int64) for x in members],
        block_successors=b_succ,
        block_predecessors=b_pred,
        areas=areas,
        stop_polygons=stop_ids,
        traffic_light_stop_lines=lights,
    )


def maps_root(explicit: str = "") -> Path:
    """The maps folder: ``explicit`` if given, else ``$NUPLAN_MAPS_ROOT``."""
    root = explicit or os.environ.get("NUPLAN_MAPS_ROOT", "")
    if not root:
        raise FileNotFoundError("no nuPlan maps folder: pass the ingest option navsim_maps_root or set NUPLAN_MAPS_ROOT")
    return Path(root).expanduser()


def map_file(root: Path, location: str) -> Path:
    """``<root>/<location>/<version>/map.gpkg`` with the version from ``<root>/nuplan-maps-v1.0.json``."""
    index = root / f"{MAP_VERSION}.json"
    try:
        version = json.loads(index.read_text())[location]["version"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SourceError(index, f"no map version for location {location!r} ({type(exc).__name__}: {exc})", field=f"{location}.version") from None
    return root / location / str(version) / "map.gpkg"


_CACHE: "OrderedDict[tuple[str, str], NuPlanMap]" = OrderedDict()


def load_map(root: Path, location: str) -> NuPlanMap:
    """The decoded map of ``location`` under ``root``, cached per process (LRU of ``MAX_CACHED_MAPS``)."""
    if location not in MAP_LOCATIONS:
        raise SourceError(root, f"unknown map location {location!r}; nuPlan has {', '.join(MAP_LOCATIONS)}", field="map_location")
    key = (str(Path(root).resolve()), location)
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    decoded = read_map(map_file(Path(root), location), location)
    _CACHE[key] = decoded
    while len(_CACHE) > MAX_CACHED_MAPS:
        _CACHE.popitem(last=False)
    return decoded


def clear_cache() -> None:
    _CACHE.clear()
