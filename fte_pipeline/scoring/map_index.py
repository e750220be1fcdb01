"""Exact, fast strict-interior point-in-polygon queries against a set of map polygons (with holes).

Semantics equal ``shapely.contains_xy`` (a point on a polygon boundary is *not* contained) up to
floating-point ties. A uniform grid classifies, per polygon, every cell as *inside* (no boundary within
the cell's circumcircle, centre inside) or *boundary*; cells absent for a polygon are outside it. Only
points in boundary cells get an exact crossing-number test, and that test visits only the polygon's edges
whose y-range overlaps the point's grid row. Points outside the grid fall back to the exact test against
every polygon whose bounding box holds them.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numba
import numpy as np

_GRID_LIMIT = 120.0  # metres: the grid never extends beyond +-this around the ego (exact fallback outside)
#: Default grid window (xmin, ymin, xmax, ymax), m, ego frame: +-_GRID_LIMIT.
GRID_WINDOW = np.array([-_GRID_LIMIT, -_GRID_LIMIT, _GRID_LIMIT, _GRID_LIMIT])


@dataclass
class PolygonIndex:
    """Index over P polygons. ``rings`` are (n, 2) closed rings (first point not repeated).

    Attributes (built by :meth:`build`):
        edges: (E, 4) x1, y1, x2, y2 of every ring edge; ``edge_poly`` (E,) owning polygon (sorted),
            ``edge_start`` (P + 1,) offsets of each polygon's edges.
        bbox: (P, 4) xmin, ymin, xmax, ymax per polygon.
        origin, cell, nx, ny: the grid (cell (ix, iy) covers origin + [ix, ix+1) * cell, ...).
        pair_cell, pair_poly, pair_inside: sparse (cell, polygon, inside?) records sorted by cell.
        cell_start: (nx*ny + 1,) offsets of each cell's records.
        band_start, band_edge: edge ids of the edges overlapping each (polygon * ny + row) band, as offsets
            (P * ny + 1,) into ``band_edge``.
        union: (ny, nx) uint8: 0 in no polygon, 1 strictly inside some polygon, 2 needs an exact test.
    """

    num_polygons: int
    edges: np.ndarray
    edge_poly: np.ndarray
    edge_start: np.ndarray
    bbox: np.ndarray
    origin: np.ndarray
    cell: float
    nx: int
    ny: int
    pair_poly: np.ndarray
    pair_inside: np.ndarray
    cell_start: np.ndarray
    band_start: np.ndarray
    band_edge: np.ndarray
    union: np.ndarray

    @classmethod
    def build(cls, polygons: list[list[np.ndarray]], cell: float = 0.5,
              window: np.ndarray = GRID_WINDOW) -> "PolygonIndex":
        """``polygons[p]`` = [shell ring, hole rings...], each (n, 2) with n >= 3 (shorter rings are dropped);
        ``window`` (xmin, ymin, xmax, ymax) bounds the grid (queries outside it take the exact fallback)."""
        rings = [(p, np.asarray(r, dtype=np.float64).reshape(-1, 2)) for p, group in enumerate(polygons) for r in group]
        rings = [(p, r) for p, r in rings if len(r) >= 3]
        pts = np.concatenate([r for _, r in rings]) if rings else np.zeros((0, 2))
        sizes = np.array([len(r) for _, r in rings], dtype=np.int64)
        owners = np.array([p for p, _ in rings], dtype=np.int64)
        return cls.from_rings(pts, np.cumsum(sizes) - sizes, sizes, owners, len(polygons), cell, window)

    @classmethod
    def from_rings(cls, pts: np.ndarray, starts: np.ndarray, sizes: np.ndarray, owners: np.ndarray, num: int,
                   cell: float = 0.5, window: np.ndarray = GRID_WINDOW) -> "PolygonIndex":
        """Index over ``num`` polygons from rings stored in ``pts`` (V, 2): ring r is the ``sizes[r]`` (>= 3) points
        from ``pts[starts[r]]`` and belongs to polygon ``owners[r]`` (non-decreasing); the grid covers the polygons'
        bounding boxes within ``window`` (xmin, ymin, xmax, ymax), m (see :meth:`build`)."""
        edges, edge_poly, edge_start, bbox, origin, nx, ny, band_start, band_edge = _index_arrays(
            np.ascontiguousarray(pts, dtype=np.float64), np.asarray(starts, dtype=np.int64),
            np.asarray(sizes, dtype=np.int64), np.asarray(owners, dtype=np.int64), num, float(cell),
            np.asarray(window, dtype=np.float64))
        index = cls(num, edges, edge_poly, edge_start, bbox, origin, float(cell), int(nx), int(ny), None, None, None,
                    band_start, band_edge, None)
        index.cell_start, index.pair_poly, index.pair_inside, index.union = _rasterize(
            edges, edge_start, band_start, band_edge, bbox, origin, float(cell), int(nx), int(ny))
        return index

    # ---------------------------------------------------------------------------------------------
    def arrays(self) -> tuple:
        """The index arrays, in the order the compiled kernels (e.g. ``box_membership``) take them."""
        return (self.edges, self.edge_start, self.band_start, self.band_edge, self.origin, self.cell, self.nx, self.ny,
                self.cell_start, self.pair_poly, self.pair_inside, self.bbox)

    def contains_pairs(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All (point index, polygon index) pairs with the point strictly inside; points (Q, 2)."""
        points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 2))
        count = _pairs_kernel(points, *self.arrays(), np.zeros(0, np.int64), np.zeros(0, np.int64))
        pt, poly = np.empty(count, np.int64), np.empty(count, np.int64)
        _pairs_kernel(points, *self.arrays(), pt, poly)
        return pt, poly

    def contains_any(self, points: np.ndarray, subset: np.ndarray | None = None) -> np.ndarray:
        """(Q,) bool: point strictly inside at least one polygon (of ``subset``, a (P,) mask); points (Q, 2)."""
        points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 2))
        if subset is None:
            return _any_kernel(points, *self.arrays(), self.union)
        return _any_of_kernel(points, *self.arrays(), np.asarray(subset, dtype=np.bool_))

    def corner_membership(self, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For (Q, 4, 2) box corners: (Q,) number of polygons holding >= 1 corner and (Q,) whether one
        polygon holds all 4 (strict interior)."""
        corners = np.ascontiguousarray(np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2))
        return _corner_kernel(corners, self.arrays())


@numba.njit(cache=True)
def _ring_edges(pts, starts, sizes, owners, num_polygons):
    """Edges of closed rings in ``pts`` (V, 2) (ring r: ``sizes[r]`` points from ``starts[r]``, owned by polygon
    ``owners[r]``): edges (n, 4) x1, y1, x2, y2 (each ring closes on its first point; n = sizes.sum()), edge_poly
    (n,) and bbox (P, 4) xmin, ymin, xmax, ymax per polygon (+-inf without edges; NaN propagates like np.minimum)."""
    n = 0
    for r in range(sizes.shape[0]):
        n += sizes[r]
    edges = np.empty((n, 4))
    edge_poly = np.empty(n, np.int64)
    bbox = np.empty((num_polygons, 4))
    bbox[:, :2], bbox[:, 2:] = np.inf, -np.inf
    e = 0
    for r in range(sizes.shape[0]):
        p, first, size = owners[r], starts[r], sizes[r]
        for i in range(first, first + size):
            j = i + 1 if i + 1 < first + size else first
            edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3] = pts[i, 0], pts[i, 1], pts[j, 0], pts[j, 1]
            edge_poly[e] = p
            e += 1
            for c in range(2):
                v = pts[i, c]
                if v < bbox[p, c] or v != v:
                    bbox[p, c] = v
                if v > bbox[p, 2 + c] or v != v:
                    bbox[p, 2 + c] = v
    return edges, edge_poly, bbox


@numba.njit(cache=True)
def _index_arrays(pts, starts, sizes, owners, num_polygons, cell, window):
    """Everything of a :class:`PolygonIndex` but its cells, from its rings (``from_rings``): edges, edge_poly,
    edge_start (P + 1,), bbox (P, 4) (+-inf where not finite), the grid over the polygons' bounding boxes clipped to
    ``window`` (xmin, ymin, xmax, ymax) (origin (2,), nx, ny) and the row bands (``_bands``)."""
    edges, edge_poly, bbox = _ring_edges(pts, starts, sizes, owners, num_polygons)
    lo = np.array([np.inf, np.inf])
    hi = np.array([-np.inf, -np.inf])
    found = False
    for p in range(num_polygons):
        if np.isfinite(bbox[p, 0]) and np.isfinite(bbox[p, 1]) and np.isfinite(bbox[p, 2]) and np.isfinite(bbox[p, 3]):
            found = True
            for c in range(2):
                lo[c] = min(lo[c], bbox[p, c])
                hi[c] = max(hi[c], bbox[p, 2 + c])
    if found:
        for c in range(2):
            lo[c] = max(lo[c], window[c])
            hi[c] = min(hi[c], window[2 + c])
            hi[c] = max(hi[c], lo[c] + cell)
    else:
        lo[:], hi[:] = 0.0, cell
    origin = np.empty(2)
    size = np.empty(2, np.int64)
    for c in range(2):
        origin[c] = np.floor(lo[c] / cell) * cell - cell
        size[c] = int(np.ceil((hi[c] - origin[c]) / cell)) + 2
    edge_start = np.zeros(num_polygons + 1, np.int64)
    for e in range(edge_poly.shape[0]):
        edge_start[edge_poly[e] + 1] += 1
    for p in range(num_polygons):
        edge_start[p + 1] += edge_start[p]
    for p in range(num_polygons):
        for c in range(4):
            if not np.isfinite(bbox[p, c]):
                bbox[p, c] = np.inf if c < 2 else -np.inf
    band_start, band_edge = _bands(edges, edge_poly, num_polygons, origin, cell, size[1])
    return edges, edge_poly, edge_start, bbox, origin, size[0], size[1], band_start, band_edge


@numba.njit(cache=True)
def _bands(edges, edge_poly, num_polygons, origin, cell, ny):
    """Edges overlapping each (polygon * ny + row) band, rows clipped to the grid: (band_start (P * ny + 1,)
    int32 offsets, band_edge int32 edge ids, ascending within a band), by a counting sort over the edges whose
    counts come from a difference array (+1 at an edge's first band, -1 past its last: no loop over its rows)."""
    n_edges = edges.shape[0]
    n_bands = num_polygons * ny
    r0 = np.empty(n_edges, np.int64)
    r1 = np.empty(n_edges, np.int64)
    change = np.zeros(n_bands + 1, np.int32)  # a polygon's last row + 1 is the next one's first: the -1 lands right
    for e in range(n_edges):
        lo = int(np.floor((min(edges[e, 1], edges[e, 3]) - origin[1]) / cell))
        hi = int(np.floor((max(edges[e, 1], edges[e, 3]) - origin[1]) / cell))
        r0[e], r1[e] = min(max(lo, 0), ny - 1), min(max(hi, 0), ny - 1)
        spans = r0[e] <= r1[e]  # not where an infinite y made hi < lo: no band, as the row loops below
        change[edge_poly[e] * ny + r0[e]] += spans
        change[edge_poly[e] * ny + r1[e] + 1] -= spans
    band_start = np.empty(n_bands + 1, np.int32)
    band_start[0] = 0
    overlapping = 0
    for k in range(n_bands):
        overlapping += change[k]
        band_start[k + 1] = band_start[k] + overlapping
    fill = band_start[:-1].copy()
    band_edge = np.empty(band_start[-1], np.int32)
    for e in range(n_edges):
        for r in range(r0[e], r1[e] + 1):
            k = edge_poly[e] * ny + r
            band_edge[fill[k]] = e
            fill[k] += 1
    return band_start, band_edge


@numba.njit(cache=True)
def _rasterize(edges, edge_start, band_start, band_edge, bbox, origin, cell, nx, ny):
    """Per polygon, classifies the grid cells of its bounding box: boundary (an edge passes within the
    cell's circumcircle) or inside (centre inside by scanline parity, no boundary); returns the records
    sorted by cell then polygon: (cell_start (nx*ny+1,), pair_poly, pair_inside, union (nx*ny,) uint8)."""
    n_poly = bbox.shape[0]
    half_diag = cell * 0.7072
    reach = half_diag + 0.01 * cell  # a cell centre farther than this from a piece is never near it
    inv = 1.0 / cell  # cell ranges only: their rounding is far inside the slack of reach, and a centre that close
    # to a scanline crossing is within half_diag of the edge, so a boundary cell either way
    lo_x = np.zeros(n_poly, np.int64)
    lo_y = np.zeros(n_poly, np.int64)
    w = np.zeros(n_poly, np.int64)
    h = np.zeros(n_poly, np.int64)
    total = 0
    for p in range(n_poly):
        if not (bbox[p, 0] <= bbox[p, 2]):
            continue
        x0 = max(int(np.floor((bbox[p, 0] - origin[0]) / cell)) - 1, 0)
        x1 = min(int(np.floor((bbox[p, 2] - origin[0]) / cell)) + 1, nx - 1)
        y0 = max(int(np.floor((bbox[p, 1] - origin[1]) / cell)) - 1, 0)
        y1 = min(int(np.floor((bbox[p, 3] - origin[1]) / cell)) + 1, ny - 1)
        if x1 < x0 or y1 < y0:
            continue
        lo_x[p], lo_y[p], w[p], h[p] = x0, y0, x1 - x0 + 1, y1 - y0 + 1
        total += w[p] * h[p]
    rec_cell = np.empty(total, np.int64)
    rec_poly = np.empty(total, np.int64)
    rec_inside = np.empty(total, np.bool_)
    n_rec = 0
    xs = np.empty(edges.shape[0] + 1)
    for p in range(n_poly):
        if w[p] == 0:
            continue
        status = np.zeros((h[p], w[p]), np.uint8)  # 1 inside, 2 boundary (3: boundary, centre inside)
        for e in range(edge_start[p], edge_start[p + 1]):
            ax, ay, bx, by = edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3]
            ux, uy = bx - ax, by - ay
            pieces = 1  # pieces of at most 4 cells; the hypot is skipped where the edge is clearly shorter
            if not (ux * ux + uy * uy < 15.99 * cell * cell):
                pieces = max(1, int(np.ceil(np.hypot(ux, uy) / (4.0 * cell))))
            for k in range(pieces):
                if pieces == 1:  # (b - a) * k / pieces at k = 0, 1 without the divisions (the same values)
                    sx, sy, tx, ty = ax + ux * 0.0, ay + uy * 0.0, ax + ux, ay + uy
                else:
                    sx, sy = ax + ux * k / pieces, ay + uy * k / pieces
                    tx, ty = ax + ux * (k + 1) / pieces, ay + uy * (k + 1) / pieces
                dx, dy = tx - sx, ty - sy
                den = dx * dx + dy * dy
                cy0 = max(int(np.ceil((min(sy, ty) - reach - origin[1]) * inv - 0.5)), lo_y[p])
                cy1 = min(int(np.floor((max(sy, ty) + reach - origin[1]) * inv - 0.5)), lo_y[p] + h[p] - 1)
                # the piece's whole reach box: pieces are short, a per-row x range costs more than it saves
                cx0 = max(int(np.ceil((min(sx, tx) - reach - origin[0]) * inv - 0.5)), lo_x[p])
                cx1 = min(int(np.floor((max(sx, tx) + reach - origin[0]) * inv - 0.5)), lo_x[p] + w[p] - 1)
                for cy in range(cy0, cy1 + 1):
                    py = origin[1] + (cy + 0.5) * cell
                    for cx in range(cx0, cx1 + 1):
                        px = origin[0] + (cx + 0.5) * cell
                        t = ((px - sx) * dx + (py - sy) * dy) / den if den > 0 else 0.0
                        t = min(1.0, max(0.0, t))
                        ex, ey = px - (sx + t * dx), py - (sy + t * dy)
                        near = np.uint8(ex * ex + ey * ey <= half_diag * half_diag)
                        status[cy - lo_y[p], cx - lo_x[p]] |= near << np.uint8(1)  # 0 / 2 here; branch-free
        for r in range(h[p]):
            yc = origin[1] + (lo_y[p] + r + 0.5) * cell
            m = 0
            key = p * ny + lo_y[p] + r  # only edges overlapping this grid row can cross its centre line
            for i in range(band_start[key], band_start[key + 1]):
                e = band_edge[i]
                y1, y2 = edges[e, 1], edges[e, 3]
                if min(y1, y2) <= yc < max(y1, y2):  # half-open: each vertex counted once
                    x1, x2 = edges[e, 0], edges[e, 2]
                    xs[m] = x1 + (yc - y1) * (x2 - x1) / (y2 - y1)
                    m += 1
            for i in range(1, m):  # insertion sort of the few crossings
                v = xs[i]
                j = i - 1
                while j >= 0 and xs[j] > v:
                    xs[j + 1] = xs[j]
                    j -= 1
                xs[j + 1] = v
            for i in range(0, m - 1, 2):  # centres between crossings: 0 -> 1 inside, 2 -> 3 boundary
                c0 = max(int(np.ceil((xs[i] - origin[0]) * inv - 0.5)), lo_x[p])
                c1 = min(int(np.floor((xs[i + 1] - origin[0]) * inv - 0.5)), lo_x[p] + w[p] - 1)
                for c in range(c0 - lo_x[p], c1 - lo_x[p] + 1):
                    status[r, c] |= np.uint8(1)
        for r in range(h[p]):
            for c in range(w[p]):
                if status[r, c] != 0:
                    rec_cell[n_rec] = (lo_y[p] + r) * nx + lo_x[p] + c
                    rec_poly[n_rec] = p
                    rec_inside[n_rec] = status[r, c] == 1
                    n_rec += 1
    n_cells = nx * ny
    cell_start = np.zeros(n_cells + 1, np.int32)
    for i in range(n_rec):
        cell_start[rec_cell[i] + 1] += 1
    for c in range(n_cells):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    pair_poly = np.empty(n_rec, np.int32)
    pair_inside = np.empty(n_rec, np.bool_)
    union = np.zeros(n_cells, np.uint8)
    for i in range(n_rec):  # stable counting sort: polygons stay ascending within a cell
        c = rec_cell[i]
        j = fill[c]
        fill[c] += 1
        pair_poly[j] = rec_poly[i]
        pair_inside[j] = rec_inside[i]
        u = union[c]
        union[c] = 1 if rec_inside[i] else (2 if u == 0 else u)  # inside wins over "needs a test"
    return cell_start, pair_poly, pair_inside, union


@numba.njit(cache=True, inline="always")
def _grid_coord(v, o, cell) -> int:
    """``int(floor((v - o) / cell))``, the grid row / column of coordinate v; the division is skipped for the default
    1 m cell (dividing by 1.0 is exact: same value)."""
    d = v - o
    if cell != 1.0:
        d = d / cell
    return int(np.floor(d))


@numba.njit(cache=True, inline="always")
def _pip(x, y, p, edges, edge_start, band_start, band_edge, origin, cell, ny) -> bool:
    """Strict containment of (x, y) in polygon p: crossing number over the edges of the point's row band
    (all of p's edges outside the grid rows); a point on an edge is outside."""
    row = _grid_coord(y, origin[1], cell)
    if 0 <= row < ny:
        key = p * ny + row
        lo, hi = band_start[key], band_start[key + 1]
    else:
        lo, hi = edge_start[p], edge_start[p + 1]
    odd = False
    for i in range(lo, hi):
        e = band_edge[i] if 0 <= row < ny else i
        x1, y1, x2, y2 = edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3]
        cross = (x2 - x1) * (y - y1) - (y2 - y1) * (x - x1)
        if cross == 0.0 and min(x1, x2) <= x <= max(x1, x2) and min(y1, y2) <= y <= max(y1, y2):
            return False
        if (y1 <= y < y2 and cross > 0.0) or (y2 <= y < y1 and cross < 0.0):
            odd = not odd
    return odd


@numba.njit(cache=True)
def _pairs_kernel(points, edges, edge_start, band_start, band_edge, origin, cell, nx, ny, cell_start, pair_poly,
                  pair_inside, bbox, out_pt, out_poly) -> int:
    """Counts (and, if out arrays are sized, writes) all (point, polygon) strict-containment pairs."""
    write = out_pt.shape[0] > 0
    n = 0
    for q in range(points.shape[0]):
        x, y = points[q, 0], points[q, 1]
        ix = _grid_coord(x, origin[0], cell)
        iy = _grid_coord(y, origin[1], cell)
        if 0 <= ix < nx and 0 <= iy < ny:
            c = iy * nx + ix
            for j in range(cell_start[c], cell_start[c + 1]):
                p = pair_poly[j]
                if pair_inside[j] or _pip(x, y, p, edges, edge_start, band_start, band_edge, origin, cell, ny):
                    if write:
                        out_pt[n], out_poly[n] = q, p
                    n += 1
        else:
            for p in range(bbox.shape[0]):
                if bbox[p, 0] <= x <= bbox[p, 2] and bbox[p, 1] <= y <= bbox[p, 3]:
                    if _pip(x, y, p, edges, edge_start, band_start, band_edge, origin, cell, ny):
                        if write:
                            out_pt[n], out_poly[n] = q, p
                        n += 1
    return n


@numba.njit(cache=True)
def _any_of_kernel(points, edges, edge_start, band_start, band_edge, origin, cell, nx, ny, cell_start, pair_poly,
                   pair_inside, bbox, subset) -> np.ndarray:
    out = np.zeros(points.shape[0], dtype=np.bool_)
    for q in range(points.shape[0]):
        x, y = points[q, 0], points[q, 1]
        ix = _grid_coord(x, origin[0], cell)
        iy = _grid_coord(y, origin[1], cell)
        if 0 <= ix < nx and 0 <= iy < ny:
            c = iy * nx + ix
            for j in range(cell_start[c], cell_start[c + 1]):
                p = pair_poly[j]
                if subset[p] and (
                    pair_inside[j] or _pip(x, y, p, edges, edge_start, band_start, band_edge, origin, cell, ny)
                ):
                    out[q] = True
                    break
        else:
            for p in range(bbox.shape[0]):
                if subset[p] and bbox[p, 0] <= x <= bbox[p, 2] and bbox[p, 1] <= y <= bbox[p, 3]:
                    if _pip(x, y, p, edges, edge_start, band_start, band_edge, origin, cell, ny):
                        out[q] = True
                        break
    return out


@numba.njit(cache=True, inline="always")
def _record(seen, counts, m, p) -> int:
    """Adds one corner hit on polygon p to the (seen, counts) list of length m; returns the new length."""
    for i in range(m):
        if seen[i] == p:
            counts[i] += 1
            return m
    if m < seen.shape[0]:
        seen[m] = p
        counts[m] = 1
        m += 1
    return m


@numba.njit(cache=True, inline="always")
def box_membership(boxes, q, seen, counts, arrays) -> tuple[int, bool]:
    """For the 4 corners boxes[q, 0..3] (boxes (Q, >= 4, 2)): the number of polygons holding >= 1 corner and
    whether one holds all 4. ``seen`` / ``counts`` are scratch int64 arrays; ``arrays`` = PolygonIndex.arrays()."""
    edges, edge_start, band_start, band_edge, origin, cell, nx, ny, cell_start, pair_poly, pair_inside, bbox = arrays
    m = 0
    for k in range(4):
        x, y = boxes[q, k, 0], boxes[q, k, 1]
        ix = _grid_coord(x, origin[0], cell)
        iy = _grid_coord(y, origin[1], cell)
        if 0 <= ix < nx and 0 <= iy < ny:
            c = iy * nx + ix
            for j in range(cell_start[c], cell_start[c + 1]):
                p = pair_poly[j]
                if pair_inside[j] or _pip(x, y, p, edges, edge_start, band_start, band_edge, origin, cell, ny):
                    m = _record(seen, counts, m, p)
        else:  # outside the grid: every polygon whose bounding box holds the point
            for p in range(bbox.shape[0]):
                if bbox[p, 0] <= x <= bbox[p, 2] and bbox[p, 1] <= y <= bbox[p, 3]:
                    if _pip(x, y, p, edges, edge_start, band_start, band_edge, origin, cell, ny):
                        m = _record(seen, counts, m, p)
    full = False
    for i in range(m):
        if counts[i] == 4:
            full = True
    return m, full


@numba.njit(cache=True)
def _corner_kernel(boxes, arrays):
    nq = boxes.shape[0]
    touched = np.zeros(nq, dtype=np.int64)
    full = np.zeros(nq, dtype=np.bool_)
    seen = np.empty(256, dtype=np.int64)
    counts = np.empty(256, dtype=np.int64)
    for q in range(nq):
        touched[q], full[q] = box_membership(boxes, q, seen, counts, arrays)
    return touched, full


@numba.njit(cache=True)
def _any_kernel(points, edges, edge_start, band_start, band_edge, origin, cell, nx, ny, cell_start, pair_poly,
                pair_inside, bbox, union) -> np.ndarray:
    out = np.zeros(points.shape[0], dtype=np.bool_)
    for q in range(points.shape[0]):
        x, y = points[q, 0], points[q, 1]
        ix = _grid_coord(x, origin[0], cell)
        iy = _grid_coord(y, origin[1], cell)
        if 0 <= ix < nx and 0 <= iy < ny:
            c = iy * nx + ix
            status = union[c]
            if status == 1:
                out[q] = True
            elif status == 2:
                for j in range(cell_start[c], cell_start[c + 1]):
                    if _pip(x, y, pair_poly[j], edges, edge_start, band_start, band_edge, origin, cell, ny):
                        out[q] = True
                        break
        else:
            for p in range(bbox.shape[0]):
                if bbox[p, 0] <= x <= bbox[p, 2] and bbox[p, 1] <= y <= bbox[p, 3]:
                    if _pip(x, y, p, edges, edge_start, band_start, band_edge, origin, cell, ny):
                        out[q] = True
                        break
    return out


@dataclass
class PolylineIndex:
    """A polyline (C, 2) with exact "distance <= threshold" queries and arc-length projections.

    A grid maps each cell to the segments within ``threshold`` of it, so a point only visits nearby
    segments; points with no nearby segment are farther than ``threshold``.
    """

    points: np.ndarray
    progress: np.ndarray
    threshold: float
    origin: np.ndarray
    cell: float
    nx: int
    ny: int
    cell_start: np.ndarray
    cell_seg: np.ndarray

    @classmethod
    def build(cls, points: np.ndarray, threshold: float, cell: float = 1.0) -> "PolylineIndex":
        """Index of the polyline ``points`` (C, >= 2) (x, y first, m; consecutive repeats dropped)."""
        pts, progress, origin, nx, ny, start, segs = _polyline_arrays(np.asarray(points, dtype=np.float64),
                                                                      float(threshold), float(cell))
        return cls(pts, progress, float(threshold), origin, float(cell), int(nx), int(ny), start, segs)

    def beyond(self, points: np.ndarray) -> np.ndarray:
        """(Q,) bool: distance from each point (Q, 2) to the polyline > threshold."""
        points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 2))
        return _beyond_kernel(points, self.points, self.threshold, self.origin, self.cell, self.nx, self.ny,
                              self.cell_start, self.cell_seg)

    def project(self, points: np.ndarray) -> np.ndarray:
        """(Q,) arc length of the nearest polyline point (first nearest segment on ties), metres."""
        points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 2))
        return _project_kernel(points, self.points, self.progress)


@numba.njit(cache=True)
def _polyline_arrays(points, threshold, cell):
    """:meth:`PolylineIndex.build`'s arrays from points (C, >= 2): the points without consecutive repeats (C', 2),
    their arc lengths (C',), m, and the grid over the threshold-padded segment boxes (origin (2,), nx, ny) with its
    cell -> segment lists (``_segment_cells``)."""
    n = points.shape[0]
    keep = np.empty(n, np.bool_)
    m = 0
    for i in range(n):
        keep[i] = i == 0 or points[i, 0] - points[i - 1, 0] != 0 or points[i, 1] - points[i - 1, 1] != 0
        m += keep[i]
    pts = np.empty((m, 2))
    j = 0
    for i in range(n):
        if keep[i]:
            pts[j, 0], pts[j, 1] = points[i, 0], points[i, 1]
            j += 1
    progress = np.zeros(m)
    for s in range(m - 1):  # the running sum np.cumsum makes
        progress[s + 1] = progress[s] + math.hypot(pts[s + 1, 0] - pts[s, 0], pts[s + 1, 1] - pts[s, 1])
    lo = np.empty((max(m - 1, 0), 2))
    hi = np.empty((max(m - 1, 0), 2))
    origin = np.empty(2)
    size = np.empty(2, np.int64)
    for c in range(2):
        for s in range(m - 1):
            a, b = pts[s, c], pts[s + 1, c]
            lo[s, c] = (a if a <= b or a != a else b) - threshold  # np.minimum / np.maximum: NaN propagates
            hi[s, c] = (a if a >= b or a != a else b) + threshold
        low, top = (lo[0, c], hi[0, c]) if m > 1 else (0.0, 1.0)  # no segment: the extent (0, 1)
        for s in range(1, m - 1):
            if lo[s, c] < low or lo[s, c] != lo[s, c]:
                low = lo[s, c]
            if hi[s, c] > top or hi[s, c] != hi[s, c]:
                top = hi[s, c]
        origin[c] = np.floor(low / cell) * cell - cell
        size[c] = int(np.ceil((top - origin[c]) / cell)) + 2
    start, segs = _segment_cells(lo, hi, origin, cell, size[0], size[1])
    return pts, progress, origin, size[0], size[1], start, segs


@numba.njit(cache=True)
def _segment_cells(lo, hi, origin, cell, nx, ny):
    """The segments whose threshold-padded bounding box (``lo`` / ``hi`` (S, 2)) overlaps each grid cell, by a
    counting sort: (start (nx*ny + 1,) int64 offsets, segment ids (int64, ascending within a cell))."""
    n = lo.shape[0]
    box = np.empty((n, 4), np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for g in range(n):
        for c in range(2):
            box[g, c] = int(np.floor((lo[g, c] - origin[c]) / cell))
            box[g, 2 + c] = int(np.floor((hi[g, c] - origin[c]) / cell))
        for row in range(box[g, 1], box[g, 3] + 1):
            for col in range(box[g, 0], box[g, 2] + 1):
                start[row * nx + col + 1] += 1
    for k in range(nx * ny):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    segs = np.empty(start[-1], np.int64)
    for g in range(n):
        for row in range(box[g, 1], box[g, 3] + 1):
            for col in range(box[g, 0], box[g, 2] + 1):
                segs[fill[row * nx + col]] = g
                fill[row * nx + col] += 1
    return start, segs


@numba.njit(cache=True, inline="always")
def _segment_distance(px, py, pts, s) -> tuple[float, float]:
    """Distance of (px, py) to segment s of the polyline and the segment parameter in [0, 1]."""
    ax, ay = pts[s, 0], pts[s, 1]
    dx, dy = pts[s + 1, 0] - ax, pts[s + 1, 1] - ay
    t = min(1.0, max(0.0, ((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy)))
    return math.hypot(px - (ax + t * dx), py - (ay + t * dy)), t


@numba.njit(cache=True, inline="always")
def _beyond_point(x, y, pts, threshold, origin, cell, nx, ny, cell_start, cell_seg) -> bool:
    """Distance from (x, y) to the polyline > threshold (:meth:`PolylineIndex.beyond` of one point)."""
    ix = _grid_coord(x, origin[0], cell)
    iy = _grid_coord(y, origin[1], cell)
    if not (0 <= ix < nx and 0 <= iy < ny):
        return True
    c = iy * nx + ix
    for j in range(cell_start[c], cell_start[c + 1]):
        if _segment_distance(x, y, pts, cell_seg[j])[0] <= threshold:
            return False
    return True


@numba.njit(cache=True)
def _beyond_kernel(points, pts, threshold, origin, cell, nx, ny, cell_start, cell_seg) -> np.ndarray:
    out = np.empty(points.shape[0], dtype=np.bool_)
    for q in range(points.shape[0]):
        out[q] = _beyond_point(points[q, 0], points[q, 1], pts, threshold, origin, cell, nx, ny, cell_start, cell_seg)
    return out


@numba.njit(cache=True)
def _project_kernel(points, pts, progress) -> np.ndarray:
    out = np.zeros(points.shape[0])
    ns = pts.shape[0] - 1
    for q in range(points.shape[0]):
        px, py = points[q, 0], points[q, 1]
        best, best_s, best_t = np.inf, 0, 0.0
        for s in range(ns):
            # the distance to the segment is at least the distance to its bounding box: skip if that is worse
            gx = max(min(pts[s, 0], pts[s + 1, 0]) - px, px - max(pts[s, 0], pts[s + 1, 0]), 0.0)
            gy = max(min(pts[s, 1], pts[s + 1, 1]) - py, py - max(pts[s, 1], pts[s + 1, 1]), 0.0)
            if gx >= best or gy >= best:
                continue
            d, t = _segment_distance(px, py, pts, s)
            if d < best:
                best, best_s, best_t = d, s, t
        if ns >= 1:
            out[q] = progress[best_s] + best_t * (progress[best_s + 1] - progress[best_s])
    return out
