"""NAVSIM's route on a nuPlan map: route correction, starting lane and the PDM-Closed centerline.

Follows navsim ``pdm_planner/utils/route_utils.py`` (``get_current_roadblock_candidates``,
``route_roadblock_correction``, ``remove_route_loops``), ``graph_search/bfs_roadblock.py``,
``graph_search/dijkstra.py`` and ``abstract_pdm_planner.py`` (``_load_route_dicts``,
``_get_starting_lane``, ``_get_discrete_centerline``), spec navsim-openscene.md §5.9, in the map's
projected (global) frame. The searches reproduce the reference data structures (BFS parents keyed by
id and depth, Dijkstra frontier in insertion order) so ties resolve the same way.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Point, Polygon, box

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.sources.nuplan_map import NuPlanMap

HEADING_ERROR_RAD = np.pi / 4
DISPLACEMENT_ERROR_M = 3.0
BACKWARD_DEPTH = 15
FORWARD_DEPTH = 30
CENTERLINE_DEPTH = 30
LOOP_OVERLAP_M2 = 1.0


@dataclass
class NavsimRoute:
    """The corrected route of one scene in the map frame.

    Attributes:
        block_ids: corrected route roadblock / roadblock-connector ids, in order.
        lane_ids: ids of every lane / connector of those blocks (NAVSIM's ``route_lane_ids``).
        start_lane: id of the starting lane (None when the route is empty).
        centerline: (C, 3) x, y, heading of the PDM-Closed centerline (consecutive duplicate vertices dropped).
    """

    block_ids: list[str]
    lane_ids: list[str]
    start_lane: str | None
    centerline: np.ndarray


def _discrete_path(line: np.ndarray) -> np.ndarray:
    """(n, 3) poses of a baseline: heading of vertex i = direction of segment i -> i+1, the last repeats."""
    d = np.diff(line, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([line, np.append(h, h[-1])[:, None]], axis=1)


def _nearest_vertex(nmap: NuPlanMap, lane: int, xy: np.ndarray) -> tuple[float, float]:
    """(distance, heading) of the baseline vertex of ``lane`` nearest to ``xy``."""
    path = _discrete_path(nmap.baselines[lane])
    d = np.hypot(path[:, 0] - xy[0], path[:, 1] - xy[1])
    k = int(np.argmin(d))
    return float(d[k]), float(path[k, 2])


def _block_tree(nmap: NuPlanMap) -> shapely.STRtree:
    """An STRtree of the map's roadblock / roadblock-connector polygons, built once per decoded map."""
    tree = getattr(nmap, "_block_tree", None)
    if tree is None:
        tree = shapely.STRtree(nmap.block_polygons)
        nmap._block_tree = tree  # type: ignore[attr-defined]
    return tree


def _candidates(nmap: NuPlanMap, pose: np.ndarray, on_route: set[str]) -> tuple[int, list[int]]:
    """The most promising block under the ego and the candidate list (``get_current_roadblock_candidates``)."""
    tree = _block_tree(nmap)
    hits = sorted(int(i) for i in tree.query(box(pose[0] - 1, pose[1] - 1, pose[0] + 1, pose[1] + 1), predicate="intersects"))
    # the devkit lists ROADBLOCK hits before ROADBLOCK_CONNECTOR hits
    cands = [i for i in hits if not nmap.block_is_connector[i]] + [i for i in hits if nmap.block_is_connector[i]]
    if not cands:
        point = Point(pose[0], pose[1])
        dist = shapely.distance(nmap.block_polygons, point)
        for is_conn in (False, True):
            layer = np.flatnonzero(nmap.block_is_connector == is_conn)
            if len(layer):
                cands.append(int(layer[np.argmin(dist[layer])]))
    on, on_err, off, off_err, block_err = [], [], [], [], []
    for b in cands:
        best_d = np.inf
        for lane in nmap.block_lanes[b]:
            d, h = _nearest_vertex(nmap, int(lane), pose)
            herr = abs(float(wrap_angle(h - pose[2])))
            best_d = min(best_d, d)
            if herr < HEADING_ERROR_RAD and d < DISPLACEMENT_ERROR_M:
                (on if nmap.block_ids[b] in on_route else off).append(b)
                (on_err if nmap.block_ids[b] in on_route else off_err).append(d)
        block_err.append(best_d)
    if on:
        return on[int(np.argmin(on_err))], on
    if off:
        return off[int(np.argmin(off_err))], off
    return cands[int(np.argmin(block_err))], cands


def _bfs(nmap: NuPlanMap, start: int, targets: list[str], max_depth: int, forward: bool) -> tuple[list[int], bool]:
    """``BreadthFirstSearchRoadBlock.search``: block path (start -> goal forward, goal -> start backward)."""
    queue: deque = deque([start, None])
    parent: dict[tuple[str, int], int | None] = {(str(nmap.block_ids[start]), 1): None}
    end, end_depth, depth, found = start, 1, 1, False
    while queue:
        current = queue.popleft()
        if depth > max_depth:
            break
        if current is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if str(nmap.block_ids[current]) in targets and depth <= max_depth:
            end, end_depth, found = current, depth, True
            break
        for nxt in (nmap.block_successors if forward else nmap.block_predecessors)[current]:
            queue.append(nxt)
            parent[(str(nmap.block_ids[nxt]), depth + 1)] = current
            end, end_depth = nxt, depth + 1
    path = [end]
    while parent.get((str(nmap.block_ids[path[-1]]), end_depth)) is not None:
        path.append(parent[(str(nmap.block_ids[path[-1]]), end_depth)])  # type: ignore[arg-type]
        end_depth -= 1
    return (path[::-1] if forward else path), found


def _remove_loops(nmap: NuPlanMap, route: list[int]) -> list[int]:
    """Truncates the route before a roadblock connector overlapping an earlier one by > 1 m^2."""
    seen: list[Polygon] = []
    for k, b in enumerate(route):
        if not nmap.block_is_connector[b]:
            continue
        poly = nmap.block_polygons[b]
        if seen and any(poly.intersects(p) and poly.intersection(p).area > LOOP_OVERLAP_M2 for p in seen):
            return route[:k] if k else route
        seen.append(poly)
    return route


def correct_route(nmap: NuPlanMap, route: list[int], pose: np.ndarray) -> list[int]:
    """``route_roadblock_correction``: block indices of the corrected route for the rear-axle ``pose`` (3,)."""
    ids = [str(nmap.block_ids[b]) for b in route]
    start, cands = _candidates(nmap, pose, set(ids))
    route = list(route)
    if str(nmap.block_ids[start]) not in ids:
        path, found = _bfs(nmap, route[0], [str(nmap.block_ids[c]) for c in cands], BACKWARD_DEPTH, forward=False)
        if found:
            route = path[:-1] + route
        else:
            path, found = _bfs(nmap, start, ids[:3], FORWARD_DEPTH, forward=True)
            if found:
                end = ids.index(str(nmap.block_ids[path[-1]]))
                route = path + route[end + 1 :]
    inserts = {}
    for k in range(len(route) - 1):
        if str(nmap.block_ids[route[k]]) in {str(nmap.block_ids[p]) for p in nmap.block_predecessors[route[k + 1]]}:
            continue
        path, found = _bfs(nmap, route[k], [str(nmap.block_ids[route[k + 1]])], FORWARD_DEPTH, forward=True)
        if found and len(path) >= 3:
            inserts[k] = path[1:-1]
    offset = 1
    for k, path in inserts.items():
        route[k + offset : k + offset] = path
        offset += len(path)
    return _remove_loops(nmap, route)


def _route_lanes(nmap: NuPlanMap, route: list[int]) -> dict[str, int]:
    """``_load_route_dicts``: de-duplicated blocks -> their interior lanes (id -> lane index), in order."""
    lanes: dict[str, int] = {}
    for b in dict.fromkeys(route):
        for lane in nmap.block_lanes[b]:
            lanes[str(nmap.lane_ids[lane])] = int(lane)
    return lanes


def starting_lane(nmap: NuPlanMap, lanes: dict[str, int], pose: np.ndarray, footprint: Polygon) -> int | None:
    """``_get_starting_lane``: on-route lane under the rear axle with the least heading error, else the first
    route lane containing the box centre, else the route lane nearest to the ego footprint."""
    rear = Point(pose[0], pose[1])
    hits, errors = [], []
    for i in lanes.values():
        if Polygon(nmap.polygons[i]).intersects(rear):
            _, h = _nearest_vertex(nmap, i, pose)
            hits.append(i)
            errors.append(abs(float(wrap_angle(h - pose[2]))))
    if hits:
        return hits[int(np.argmin(errors))]
    centre = footprint.centroid
    best, best_d = None, np.inf
    for i in lanes.values():
        poly = Polygon(nmap.polygons[i])
        if poly.contains(centre):
            return i
        d = poly.distance(footprint)
        if d < best_d:
            best, best_d = i, d
    return best


def _dijkstra(nmap: NuPlanMap, start: int, allowed: dict[str, int], target_block: str) -> list[int]:
    """``Dijkstra.search``: lane path from ``start`` to a lane of ``target_block`` (else the cheapest deepest)."""
    lengths = {}

    def cost(i: int) -> float:
        if i not in lengths:
            lengths[i] = float(np.sum(np.hypot(*np.diff(nmap.baselines[i], axis=0).T)))
        return lengths[i]

    queue, frontier, dist, depth = [start], [str(nmap.lane_ids[start])], [1.0], [1]
    parent: dict[str, int | None] = {str(nmap.lane_ids[start]): None}
    expanded, expanded_ids, expanded_dist, expanded_depth = [], set(), [], []
    end, found = start, False
    while queue:
        d, k = min((v, j) for j, v in enumerate(dist))
        current, cur_depth = queue[k], depth[k]
        del dist[k], queue[k], frontier[k], depth[k]
        if str(nmap.roadblock_ids[current]) == target_block:
            end, found = current, True
            break
        expanded.append(current)
        expanded_ids.add(str(nmap.lane_ids[current]))
        expanded_dist.append(d)
        expanded_depth.append(cur_depth)
        for nxt in nmap.successors[current]:
            nid = str(nmap.lane_ids[nxt])
            if nid not in allowed:
                continue
            alt = d + cost(nxt)
            if nid not in expanded_ids and nid not in frontier:
                parent[nid] = current
                queue.append(nxt)
                frontier.append(nid)
                dist.append(alt)
                depth.append(cur_depth + 1)
            elif nid in frontier:
                j = frontier.index(nid)
                if alt < dist[j]:
                    parent[nid] = current
                    dist[j] = alt
                    depth[j] = cur_depth + 1
    if not found:
        deepest = max(expanded_depth)
        at = [j for j, v in enumerate(expanded_depth) if v == deepest]
        end = expanded[min((expanded_dist[j], j) for j in at)[1]]
    path = [end]
    while parent[str(nmap.lane_ids[path[-1]])] is not None:
        path.append(parent[str(nmap.lane_ids[path[-1]])])  # type: ignore[arg-type]
    return path[::-1]


def navsim_route(nmap: NuPlanMap, roadblock_ids: list[str], pose: np.ndarray, footprint: Polygon) -> NavsimRoute:
    """The corrected route, route lanes, starting lane and centerline of a scene (rear-axle ``pose`` (3,)).

    Ids of ``roadblock_ids`` not in the map are skipped (NAVSIM would crash on them); an empty route
    gives an empty result.
    """
    lookup = nmap.block_lookup()
    route = [lookup[str(x)] for x in dict.fromkeys(str(r) for r in roadblock_ids) if str(x) in lookup]
    if not route:
        return NavsimRoute([], [], None, np.zeros((0, 3)))
    route = list(dict.fromkeys(correct_route(nmap, route, pose)))
    lanes = _route_lanes(nmap, route)
    start = starting_lane(nmap, lanes, pose, footprint)
    if start is None:
        return NavsimRoute([str(nmap.block_ids[b]) for b in route], list(lanes), None, np.zeros((0, 3)))
    block_ids = [str(nmap.block_ids[b]) for b in route]
    own = str(nmap.roadblock_ids[start])
    first = block_ids.index(own) if own in block_ids else 0
    window = block_ids[first : first + CENTERLINE_DEPTH]
    plan = _dijkstra(nmap, start, lanes, window[-1])
    points = np.concatenate([_discrete_path(nmap.baselines[i]) for i in plan], axis=0)
    keep = np.r_[True, np.any(np.diff(points[:, :2], axis=0) != 0, axis=1)]
    return NavsimRoute(block_ids, list(lanes), str(nmap.lane_ids[start]), points[keep])
