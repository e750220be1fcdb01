"""Operations on :class:`~fte_pipeline.scene.datatypes.MapData`: building, cropping, transforming.

Adapters build a log's map in the global (city) frame with :func:`build_map`; windowing then calls
:func:`crop_map` and :func:`transform_map` per scene. Crops keep whole map objects (lanes and area
polygons are never clipped), like nuPlan's ``get_proximal_map_objects``.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon

from fte_pipeline.geometry.se2 import points_to_local
from fte_pipeline.scene.datatypes import MapData, MapLayer, Ragged


def _str_array(items) -> np.ndarray:
    out = np.empty(len(items), dtype=object)
    out[:] = [str(v) for v in items]
    return out


def lane_polygon(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(n_l + n_r, 2) ring of a lane from its (n_l, 2) left and (n_r, 2) right boundaries (same direction)."""
    return np.concatenate([np.asarray(left, float)[:, :2], np.asarray(right, float)[::-1, :2]], axis=0)


def resample_polyline(points: np.ndarray, num: int) -> np.ndarray:
    """(num, 2) points at equal arc-length spacing along an (n, 2) polyline (n >= 1)."""
    points = np.asarray(points, dtype=np.float64)[:, :2]
    if len(points) == 1:
        return np.repeat(points, num, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if s[-1] <= 0.0:
        return np.repeat(points[:1], num, axis=0)
    t = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)


def centerline_from_boundaries(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(n, 2) lane centerline: the mean of both boundaries resampled to n = max(n_l, n_r) points by arc length."""
    num = max(len(left), len(right), 2)
    return 0.5 * (resample_polyline(left, num) + resample_polyline(right, num))


def polygon_rings(geometry) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """(shell, holes) rings of every polygon of a shapely (multi)polygon; rings without the repeated last point."""
    polys = list(geometry.geoms) if isinstance(geometry, MultiPolygon) else [geometry] if isinstance(geometry, Polygon) else []
    out = []
    for poly in polys:
        if poly.is_empty:
            continue
        shell = np.asarray(poly.exterior.coords, dtype=np.float64)[:-1, :2]
        holes = [np.asarray(r.coords, dtype=np.float64)[:-1, :2] for r in poly.interiors]
        out.append((shell, holes))
    return out


#: lane-union drivable areas are closed morphologically with this radius (metres): cracks and notches narrower
#: than twice it (the slivers between lane polygons where segments meet at an angle or widths disagree) are filled.
CRACK_CLOSING_RADIUS = 0.5
#: mitre limit of the closing (shapely ``buffer``): corners sharper than this ratio are bevelled.
CLOSING_MITRE_LIMIT = 10.0


def union_rings(rings: list[np.ndarray], closing_radius: float = 0.0) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """The union of (n_i, 2) polygon rings as (shell, holes) rings, optionally closed morphologically.

    The closing is a dilation then an erosion by ``closing_radius`` with mitred joins: gaps, holes and notches
    narrower than ``2 * closing_radius`` disappear, while straight edges and corners (up to
    ``CLOSING_MITRE_LIMIT``) come back where they were, so the area grows only inside the closed gaps.
    Output is normalised (canonical ring order and start points): deterministic.
    """
    rings = [r for r in rings if len(r) >= 3]
    if not rings:
        return []
    union = shapely.union_all(shapely.make_valid(np.array([Polygon(r) for r in rings], dtype=object)))
    if closing_radius > 0:
        kwargs = {"join_style": "mitre", "mitre_limit": CLOSING_MITRE_LIMIT}
        union = shapely.buffer(shapely.buffer(union, closing_radius, **kwargs), -closing_radius, **kwargs)
    union = shapely.normalize(union)
    if not isinstance(union, (Polygon, MultiPolygon)):
        union = MultiPolygon([g for g in getattr(union, "geoms", []) if isinstance(g, Polygon)])
    return polygon_rings(union)


def intersection_areas(lane_polygons: Ragged, is_intersection: np.ndarray) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """INTERSECTION area polygons: the union of the polygons of all intersection lanes, as (shell, holes) rings."""
    idx = np.flatnonzero(is_intersection & (lane_polygons.lengths() >= 3))
    return union_rings([lane_polygons[int(i)] for i in idx])


def _mean_direction(centerline: np.ndarray) -> np.ndarray:
    """(2,) unit vector from the first to the last point of a polyline (zero if degenerate)."""
    c = np.asarray(centerline, dtype=np.float64).reshape(-1, 2)
    d = c[-1] - c[0] if len(c) >= 2 else np.zeros(2)
    n = np.hypot(*d)
    return d / n if n > 1e-9 else np.zeros(2)


def build_map(
    lane_ids: list[str],
    centerlines: list[np.ndarray],
    polygons: list[np.ndarray],
    is_intersection: list[bool],
    lane_types: list[str],
    left_marks: list[str],
    right_marks: list[str],
    successors: list[list[str]],
    predecessors: list[list[str]],
    left_neighbors: list[str | None],
    right_neighbors: list[str | None],
    areas: list[tuple[str, MapLayer, np.ndarray, list[np.ndarray]]],
    add_intersections: bool = True,
    radius: float = float("inf"),
    speed_limits: list[float] | None = None,
) -> MapData:
    """Assembles a global-frame :class:`MapData` from per-lane lists and (id, layer, shell, holes) areas.

    Topology is given by lane ids and resolved to indices; links to unknown lanes are dropped, and so
    are neighbour links to lanes running the other way (AV2 links oncoming lanes as neighbours too,
    while ``MapData`` neighbours are same-direction lanes by contract).
    With ``add_intersections`` the union of intersection lanes is appended as INTERSECTION areas
    (ids ``intersection_<k>``), so the PDM scorer sees intersections as drivable. ``speed_limits``
    (m/s per lane, NaN unknown) defaults to unknown everywhere.
    """
    index = {str(lane_id): i for i, lane_id in enumerate(lane_ids)}

    def links(lists: list[list[str]]) -> Ragged:
        return Ragged.from_list([[index[str(x)] for x in ids if str(x) in index] for ids in lists], (), np.int64)

    directions = np.array([_mean_direction(c) for c in centerlines]).reshape(-1, 2)

    def neighbor(ids: list[str | None]) -> np.ndarray:
        out = np.array([index.get(str(x), -1) if x is not None else -1 for x in ids], dtype=np.int64)
        linked = np.flatnonzero(out >= 0)
        same_way = np.einsum("ij,ij->i", directions[linked], directions[out[linked]]) > 0.0
        out[linked[~same_way]] = -1
        return out

    lane_polygons = Ragged.from_list(polygons, (2,))
    is_int = np.asarray(is_intersection, dtype=bool).reshape(-1)
    all_areas = list(areas)
    if add_intersections:
        all_areas += [(f"intersection_{k}", MapLayer.INTERSECTION, shell, holes) for k, (shell, holes) in enumerate(intersection_areas(lane_polygons, is_int))]
    holes, owners = [], []
    for a, (_, _, _, area_holes) in enumerate(all_areas):
        holes += list(area_holes)
        owners += [a] * len(area_holes)
    return MapData(
        lane_ids=_str_array(lane_ids),
        lane_centerlines=Ragged.from_list(centerlines, (2,)),
        lane_polygons=lane_polygons,
        lane_is_intersection=is_int,
        lane_types=_str_array(lane_types),
        lane_left_marks=_str_array(left_marks),
        lane_right_marks=_str_array(right_marks),
        lane_successors=links(successors),
        lane_predecessors=links(predecessors),
        lane_left_neighbors=neighbor(left_neighbors),
        lane_right_neighbors=neighbor(right_neighbors),
        area_ids=_str_array([a[0] for a in all_areas]),
        area_layers=np.array([int(a[1]) for a in all_areas], dtype=np.int8),
        area_polygons=Ragged.from_list([a[2] for a in all_areas], (2,)),
        area_holes=Ragged.from_list(holes, (2,)),
        area_hole_owner=np.asarray(owners, dtype=np.int64),
        radius=radius,
        lane_speed_limits=None if speed_limits is None else np.asarray(speed_limits, dtype=np.float64).reshape(-1),
    )


def _ragged_bbox_distance(ragged: Ragged, center: np.ndarray) -> np.ndarray:
    """(N,) distance from ``center`` (2,) to the axis-aligned bounding box of each item (inf for empty items)."""
    n = len(ragged)
    out = np.full(n, np.inf)
    nonempty = ragged.lengths() > 0
    if not nonempty.any() or len(ragged.values) == 0:
        return out
    starts = ragged.offsets[:-1][nonempty]
    lo = np.minimum.reduceat(ragged.values, starts, axis=0)
    hi = np.maximum.reduceat(ragged.values, starts, axis=0)
    gap = np.maximum(np.maximum(lo - center, center - hi), 0.0)
    out[nonempty] = np.linalg.norm(gap, axis=1)
    return out


def _remap_links(links: Ragged, keep: np.ndarray, new_index: np.ndarray) -> Ragged:
    """Links of the kept items, re-indexed; links to dropped items are removed."""
    owner = np.repeat(np.arange(len(links)), links.lengths())
    target = links.values.astype(np.int64)
    ok = keep[owner] & (new_index[target] >= 0) if len(target) else np.zeros(0, dtype=bool)
    kept_owner = new_index[owner[ok]]
    counts = np.bincount(kept_owner, minlength=int(keep.sum()))
    return Ragged(values=new_index[target[ok]].astype(np.int64), offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))


def _take_ragged(ragged: Ragged, idx: np.ndarray) -> Ragged:
    """Items ``idx`` (sorted, unique) of ``ragged`` without a Python loop over points."""
    lengths = ragged.lengths()[idx]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    if lengths.sum() == 0:
        return Ragged(values=ragged.values[:0].copy(), offsets=offsets)
    starts = ragged.offsets[:-1][idx]
    point_idx = np.repeat(starts - offsets[:-1], lengths) + np.arange(offsets[-1])
    return Ragged(values=ragged.values[point_idx], offsets=offsets)


def crop_map(m: MapData, center: np.ndarray, radius: float) -> MapData:
    """The lanes and areas whose bounding box comes within ``radius`` metres of ``center`` (2,); whole objects kept."""
    center = np.asarray(center, dtype=np.float64)[:2]
    lane_d = np.minimum(_ragged_bbox_distance(m.lane_centerlines, center), _ragged_bbox_distance(m.lane_polygons, center))
    keep = lane_d <= radius
    idx = np.flatnonzero(keep)
    new_index = np.full(m.num_lanes, -1, dtype=np.int64)
    new_index[idx] = np.arange(len(idx))

    def neighbor(arr: np.ndarray) -> np.ndarray:
        arr = arr[idx]
        return np.where(arr >= 0, new_index[np.maximum(arr, 0)], -1).astype(np.int64)

    area_keep = _ragged_bbox_distance(m.area_polygons, center) <= radius
    area_idx = np.flatnonzero(area_keep)
    area_new = np.full(len(m.area_ids), -1, dtype=np.int64)
    area_new[area_idx] = np.arange(len(area_idx))
    hole_idx = np.flatnonzero(area_keep[m.area_hole_owner]) if len(m.area_hole_owner) else np.zeros(0, dtype=np.int64)
    return MapData(
        lane_ids=m.lane_ids[idx],
        lane_centerlines=_take_ragged(m.lane_centerlines, idx),
        lane_polygons=_take_ragged(m.lane_polygons, idx),
        lane_is_intersection=m.lane_is_intersection[idx],
        lane_types=m.lane_types[idx],
        lane_left_marks=m.lane_left_marks[idx],
        lane_right_marks=m.lane_right_marks[idx],
        lane_successors=_remap_links(m.lane_successors, keep, new_index),
        lane_predecessors=_remap_links(m.lane_predecessors, keep, new_index),
        lane_left_neighbors=neighbor(m.lane_left_neighbors),
        lane_right_neighbors=neighbor(m.lane_right_neighbors),
        area_ids=m.area_ids[area_idx],
        area_layers=m.area_layers[area_idx],
        area_polygons=_take_ragged(m.area_polygons, area_idx),
        area_holes=_take_ragged(m.area_holes, hole_idx),
        area_hole_owner=area_new[m.area_hole_owner[hole_idx]].astype(np.int64),
        radius=float(radius),
        lane_speed_limits=m.lane_speed_limits[idx],
    )


def transform_map(m: MapData, origin: np.ndarray) -> MapData:
    """``m`` with every point expressed in the frame of the global pose ``origin`` (3,) = x, y, heading."""

    def tf(r: Ragged) -> Ragged:
        return Ragged(values=points_to_local(r.values, origin) if len(r.values) else r.values.copy(), offsets=r.offsets.copy())

    return MapData(
        lane_ids=m.lane_ids,
        lane_centerlines=tf(m.lane_centerlines),
        lane_polygons=tf(m.lane_polygons),
        lane_is_intersection=m.lane_is_intersection,
        lane_types=m.lane_types,
        lane_left_marks=m.lane_left_marks,
        lane_right_marks=m.lane_right_marks,
        lane_successors=m.lane_successors,
        lane_predecessors=m.lane_predecessors,
        lane_left_neighbors=m.lane_left_neighbors,
        lane_right_neighbors=m.lane_right_neighbors,
        area_ids=m.area_ids,
        area_layers=m.area_layers,
        area_polygons=tf(m.area_polygons),
        area_holes=tf(m.area_holes),
        area_hole_owner=m.area_hole_owner,
        radius=m.radius,
        lane_speed_limits=m.lane_speed_limits,
    )
