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

import numba
import numpy as np

_GRID_LIMIT = 200.0  # metres: the grid never extends beyond +-this around the ego
_SUBSEG = 4.0  # sub-segment length used for boundary rasterisation, in cells


def _expand_ranges(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ragged ranges [starts_i, starts_i + counts_i): (owner index per element, element values)."""
    counts = np.asarray(counts, dtype=np.int64)
    total = int(counts.sum())
    owner = np.repeat(np.arange(len(counts)), counts)
    if total == 0:
        return owner, np.zeros(0, dtype=np.int64)
    first = np.cumsum(counts) - counts
    values = np.arange(total) - np.repeat(first, counts) + np.repeat(np.asarray(starts, dtype=np.int64), counts)
    return owner, values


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
        band_key, band_edge: sorted (polygon * ny + row) keys and edge ids of edges overlapping that row.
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
    band_key: np.ndarray
    band_edge: np.ndarray
    union: np.ndarray

    @classmethod
    def build(cls, polygons: list[list[np.ndarray]], cell: float = 0.5) -> "PolygonIndex":
        """``polygons[p]`` = [shell ring, hole rings...], each (n, 2) with n >= 3 (shorter rings are dropped)."""
        edge_list, owner = [], []
        for p, rings in enumerate(polygons):
            for ring in rings:
                ring = np.asarray(ring, dtype=np.float64).reshape(-1, 2)
                if len(ring) < 3:
                    continue
                nxt = np.roll(ring, -1, axis=0)
                edge_list.append(np.concatenate([ring, nxt], axis=1))
                owner.append(np.full(len(ring), p, dtype=np.int64))
        num = len(polygons)
        edges = np.concatenate(edge_list) if edge_list else np.zeros((0, 4))
        edge_poly = np.concatenate(owner) if owner else np.zeros(0, dtype=np.int64)
        bbox = np.full((num, 4), np.nan)
        if len(edges):
            for j, fn in enumerate((np.minimum, np.minimum, np.maximum, np.maximum)):
                init = np.inf if j < 2 else -np.inf
                vals = np.full(num, init)
                coord = np.minimum(edges[:, j % 2], edges[:, j % 2 + 2]) if j < 2 else np.maximum(
                    edges[:, j % 2], edges[:, j % 2 + 2]
                )
                fn.at(vals, edge_poly, coord)
                bbox[:, j] = vals
        has = np.isfinite(bbox).all(axis=1)
        if has.any():
            lo = np.maximum(np.min(bbox[has, :2], axis=0), -_GRID_LIMIT)
            hi = np.minimum(np.max(bbox[has, 2:], axis=0), _GRID_LIMIT)
            hi = np.maximum(hi, lo + cell)
        else:
            lo, hi = np.zeros(2), np.full(2, cell)
        origin = np.floor(lo / cell) * cell - cell
        nx, ny = (np.ceil((hi - origin) / cell).astype(np.int64) + 2).tolist()
        edge_start = np.searchsorted(edge_poly, np.arange(num + 1)).astype(np.int64)
        bbox = np.where(np.isfinite(bbox), bbox, np.array([np.inf, np.inf, -np.inf, -np.inf]))
        index = cls(num, edges, edge_poly, edge_start, bbox, origin, float(cell), int(nx), int(ny), *([None] * 6))
        index._build_bands()
        index._build_cells()
        return index

    # ---------------------------------------------------------------------------------------------
    def _rows_of(self, y: np.ndarray) -> np.ndarray:
        return np.floor((y - self.origin[1]) / self.cell).astype(np.int64)

    def _build_bands(self) -> None:
        e = self.edges
        r0 = np.clip(self._rows_of(np.minimum(e[:, 1], e[:, 3])), 0, self.ny - 1)
        r1 = np.clip(self._rows_of(np.maximum(e[:, 1], e[:, 3])), 0, self.ny - 1)
        owner, rows = _expand_ranges(r0, r1 - r0 + 1)
        key = self.edge_poly[owner] * self.ny + rows
        order = np.argsort(key, kind="stable")
        self.band_key, self.band_edge = key[order], owner[order]

    def _build_cells(self) -> None:
        cell, nx, ny = self.cell, self.nx, self.ny
        e = self.edges
        # Boundary cells: every cell whose circumcircle meets an edge (conservative, tight).
        length = np.hypot(e[:, 2] - e[:, 0], e[:, 3] - e[:, 1])
        pieces = np.maximum(1, np.ceil(length / (_SUBSEG * cell))).astype(np.int64)
        seg_owner, piece = _expand_ranges(np.zeros(len(e), dtype=np.int64), pieces)
        t0 = piece / pieces[seg_owner]
        t1 = (piece + 1) / pieces[seg_owner]
        eo = e[seg_owner]
        ax, ay = eo[:, 0] + (eo[:, 2] - eo[:, 0]) * t0, eo[:, 1] + (eo[:, 3] - eo[:, 1]) * t0
        bx, by = eo[:, 0] + (eo[:, 2] - eo[:, 0]) * t1, eo[:, 1] + (eo[:, 3] - eo[:, 1]) * t1
        block = int(_SUBSEG) + 3
        base_x = np.floor((np.minimum(ax, bx) - self.origin[0]) / cell).astype(np.int64) - 1
        base_y = np.floor((np.minimum(ay, by) - self.origin[1]) / cell).astype(np.int64) - 1
        off = np.arange(block)
        cx = base_x[:, None, None] + off[None, None, :]
        cy = base_y[:, None, None] + off[None, :, None]
        px = self.origin[0] + (cx + 0.5) * cell
        py = self.origin[1] + (cy + 0.5) * cell
        dx, dy = (bx - ax)[:, None, None], (by - ay)[:, None, None]
        den = dx * dx + dy * dy
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(den > 0, ((px - ax[:, None, None]) * dx + (py - ay[:, None, None]) * dy) / den, 0.0)
        t = np.clip(t, 0.0, 1.0)
        dist = np.hypot(px - (ax[:, None, None] + t * dx), py - (ay[:, None, None] + t * dy))
        near = (dist <= cell * 0.7072) & (cx >= 0) & (cx < nx) & (cy >= 0) & (cy < ny)
        poly_b = np.broadcast_to(self.edge_poly[seg_owner][:, None, None], near.shape)[near]
        key_b = np.unique(poly_b * (nx * ny) + (cy * nx + cx)[near])
        # Inside cells: scanline over row centres, cells whose centre lies between crossing pairs.
        key_i = self._inside_cell_keys()
        key_i = key_i[~np.isin(key_i, key_b, assume_unique=True)]
        keys = np.concatenate([key_b, key_i])
        inside = np.concatenate([np.zeros(len(key_b), bool), np.ones(len(key_i), bool)])
        cells = keys % (nx * ny)
        order = np.lexsort((keys // (nx * ny), cells))
        cells = cells[order]
        self.pair_poly = (keys // (nx * ny))[order]
        self.pair_inside = inside[order]
        self.cell_start = np.searchsorted(cells, np.arange(nx * ny + 1)).astype(np.int64)
        union = np.zeros(nx * ny, dtype=np.uint8)
        union[cells[~self.pair_inside]] = 2
        union[cells[self.pair_inside]] = 1
        self.union = union

    def _inside_cell_keys(self) -> np.ndarray:
        e, cell, nx, ny = self.edges, self.cell, self.nx, self.ny
        y1, y2 = e[:, 1], e[:, 3]
        # Rows whose centre y_c satisfies min(y) <= y_c < max(y) (half-open: vertices counted once).
        lo = np.ceil((np.minimum(y1, y2) - self.origin[1]) / cell - 0.5).astype(np.int64)
        hi = np.ceil((np.maximum(y1, y2) - self.origin[1]) / cell - 0.5).astype(np.int64) - 1
        lo, hi = np.maximum(lo, 0), np.minimum(hi, ny - 1)
        owner, rows = _expand_ranges(lo, np.maximum(hi - lo + 1, 0))
        if len(owner) == 0:
            return np.zeros(0, dtype=np.int64)
        yc = self.origin[1] + (rows + 0.5) * cell
        eo = e[owner]
        xc = eo[:, 0] + (yc - eo[:, 1]) * (eo[:, 2] - eo[:, 0]) / (eo[:, 3] - eo[:, 1])
        poly = self.edge_poly[owner]
        order = np.lexsort((xc, rows, poly))
        poly, rows, xc = poly[order], rows[order], xc[order]
        # Consecutive crossings of the same (polygon, row) pair up as [enter, exit) intervals.
        grp = poly * ny + rows
        first = np.r_[True, grp[1:] != grp[:-1]]
        rank = np.arange(len(grp)) - np.maximum.accumulate(np.where(first, np.arange(len(grp)), 0))
        enter = np.flatnonzero(rank % 2 == 0)
        enter = enter[enter + 1 < len(grp)]
        enter = enter[grp[enter + 1] == grp[enter]]
        x_in, x_out = xc[enter], xc[enter + 1]
        c0 = np.maximum(np.ceil((x_in - self.origin[0]) / cell - 0.5).astype(np.int64), 0)
        c1 = np.minimum(np.floor((x_out - self.origin[0]) / cell - 0.5).astype(np.int64), nx - 1)
        which, cols = _expand_ranges(c0, np.maximum(c1 - c0 + 1, 0))
        return np.unique(poly[enter][which] * (nx * ny) + rows[enter][which] * nx + cols)

    # ---------------------------------------------------------------------------------------------
    def _arrays(self):
        return (self.edges, self.edge_start, self.band_key, self.band_edge, self.origin, self.cell, self.nx, self.ny,
                self.cell_start, self.pair_poly, self.pair_inside, self.bbox)

    def contains_pairs(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All (point index, polygon index) pairs with the point strictly inside; points (Q, 2)."""
        points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 2))
        count = _pairs_kernel(points, *self._arrays(), np.zeros(0, np.int64), np.zeros(0, np.int64))
        pt, poly = np.empty(count, np.int64), np.empty(count, np.int64)
        _pairs_kernel(points, *self._arrays(), pt, poly)
        return pt, poly

    def contains_any(self, points: np.ndarray, subset: np.ndarray | None = None) -> np.ndarray:
        """(Q,) bool: point strictly inside at least one polygon (of ``subset``, a (P,) mask); points (Q, 2)."""
        points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 2))
        if subset is None:
            return _any_kernel(points, *self._arrays(), self.union)
        return _any_of_kernel(points, *self._arrays(), np.asarray(subset, dtype=np.bool_))

    def corner_membership(self, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For (Q, 4, 2) box corners: (Q,) number of polygons holding >= 1 corner and (Q,) whether one
        polygon holds all 4 (strict interior)."""
        corners = np.ascontiguousarray(np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2))
        return _corner_kernel(corners, *self._arrays())


@numba.njit(cache=True)
def _pip(x, y, p, edges, edge_start, band_key, band_edge, origin, cell, ny) -> bool:
    """Strict containment of (x, y) in polygon p: crossing number over the edges of the point's row band
    (all of p's edges outside the grid rows); a point on an edge is outside."""
    row = int(np.floor((y - origin[1]) / cell))
    if 0 <= row < ny:
        key = p * ny + row
        lo = np.searchsorted(band_key, key, side="left")
        hi = np.searchsorted(band_key, key, side="right")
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
def _pairs_kernel(points, edges, edge_start, band_key, band_edge, origin, cell, nx, ny, cell_start, pair_poly,
                  pair_inside, bbox, out_pt, out_poly) -> int:
    """Counts (and, if out arrays are sized, writes) all (point, polygon) strict-containment pairs."""
    write = out_pt.shape[0] > 0
    n = 0
    for q in range(points.shape[0]):
        x, y = points[q, 0], points[q, 1]
        ix = int(np.floor((x - origin[0]) / cell))
        iy = int(np.floor((y - origin[1]) / cell))
        if 0 <= ix < nx and 0 <= iy < ny:
            c = iy * nx + ix
            for j in range(cell_start[c], cell_start[c + 1]):
                p = pair_poly[j]
                if pair_inside[j] or _pip(x, y, p, edges, edge_start, band_key, band_edge, origin, cell, ny):
                    if write:
                        out_pt[n], out_poly[n] = q, p
                    n += 1
        else:
            for p in range(bbox.shape[0]):
                if bbox[p, 0] <= x <= bbox[p, 2] and bbox[p, 1] <= y <= bbox[p, 3]:
                    if _pip(x, y, p, edges, edge_start, band_key, band_edge, origin, cell, ny):
                        if write:
                            out_pt[n], out_poly[n] = q, p
                        n += 1
    return n


@numba.njit(cache=True)
def _any_of_kernel(points, edges, edge_start, band_key, band_edge, origin, cell, nx, ny, cell_start, pair_poly,
                   pair_inside, bbox, subset) -> np.ndarray:
    out = np.zeros(points.shape[0], dtype=np.bool_)
    for q in range(points.shape[0]):
        x, y = points[q, 0], points[q, 1]
        ix = int(np.floor((x - origin[0]) / cell))
        iy = int(np.floor((y - origin[1]) / cell))
        if 0 <= ix < nx and 0 <= iy < ny:
            c = iy * nx + ix
            for j in range(cell_start[c], cell_start[c + 1]):
                p = pair_poly[j]
                if subset[p] and (pair_inside[j] or _pip(x, y, p, edges, edge_start, band_key, band_edge, origin, cell, ny)):
                    out[q] = True
                    break
        else:
            for p in range(bbox.shape[0]):
                if subset[p] and bbox[p, 0] <= x <= bbox[p, 2] and bbox[p, 1] <= y <= bbox[p, 3]:
                    if _pip(x, y, p, edges, edge_start, band_key, band_edge, origin, cell, ny):
                        out[q] = True
                        break
    return out


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def _corner_kernel(corners, edges, edge_start, band_key, band_edge, origin, cell, nx, ny, cell_start, pair_poly,
                   pair_inside, bbox):
    nq = corners.shape[0]
    touched = np.zeros(nq, dtype=np.int64)
    full = np.zeros(nq, dtype=np.bool_)
    seen = np.empty(256, dtype=np.int64)
    counts = np.empty(256, dtype=np.int64)
    for q in range(nq):
        m = 0
        for k in range(4):
            x, y = corners[q, k, 0], corners[q, k, 1]
            ix = int(np.floor((x - origin[0]) / cell))
            iy = int(np.floor((y - origin[1]) / cell))
            if 0 <= ix < nx and 0 <= iy < ny:
                c = iy * nx + ix
                for j in range(cell_start[c], cell_start[c + 1]):
                    p = pair_poly[j]
                    if pair_inside[j] or _pip(x, y, p, edges, edge_start, band_key, band_edge, origin, cell, ny):
                        m = _record(seen, counts, m, p)
            else:  # outside the grid: every polygon whose bounding box holds the point
                for p in range(bbox.shape[0]):
                    if bbox[p, 0] <= x <= bbox[p, 2] and bbox[p, 1] <= y <= bbox[p, 3]:
                        if _pip(x, y, p, edges, edge_start, band_key, band_edge, origin, cell, ny):
                            m = _record(seen, counts, m, p)
        touched[q] = m
        for i in range(m):
            if counts[i] == 4:
                full[q] = True
    return touched, full


@numba.njit(cache=True)
def _any_kernel(points, edges, edge_start, band_key, band_edge, origin, cell, nx, ny, cell_start, pair_poly,
                pair_inside, bbox, union) -> np.ndarray:
    out = np.zeros(points.shape[0], dtype=np.bool_)
    for q in range(points.shape[0]):
        x, y = points[q, 0], points[q, 1]
        ix = int(np.floor((x - origin[0]) / cell))
        iy = int(np.floor((y - origin[1]) / cell))
        if 0 <= ix < nx and 0 <= iy < ny:
            c = iy * nx + ix
            status = union[c]
            if status == 1:
                out[q] = True
            elif status == 2:
                for j in range(cell_start[c], cell_start[c + 1]):
                    if _pip(x, y, pair_poly[j], edges, edge_start, band_key, band_edge, origin, cell, ny):
                        out[q] = True
                        break
        else:
            for p in range(bbox.shape[0]):
                if bbox[p, 0] <= x <= bbox[p, 2] and bbox[p, 1] <= y <= bbox[p, 3]:
                    if _pip(x, y, p, edges, edge_start, band_key, band_edge, origin, cell, ny):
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
        pts = np.asarray(points, dtype=np.float64)[:, :2]
        keep = np.r_[True, np.any(np.diff(pts, axis=0) != 0, axis=1)]
        pts = pts[keep]
        progress = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
        a, b = pts[:-1], pts[1:]
        lo = np.minimum(a, b) - threshold
        hi = np.maximum(a, b) + threshold
        origin = np.floor((lo.min(axis=0) if len(lo) else np.zeros(2)) / cell) * cell - cell
        top = hi.max(axis=0) if len(hi) else np.ones(2)
        nx, ny = (np.ceil((top - origin) / cell).astype(np.int64) + 2).tolist()
        i0 = np.floor((lo - origin) / cell).astype(np.int64)
        i1 = np.floor((hi - origin) / cell).astype(np.int64)
        seg, col = _expand_ranges(i0[:, 0], i1[:, 0] - i0[:, 0] + 1)
        rows0, rows1 = i0[seg, 1], i1[seg, 1]
        seg2, row = _expand_ranges(rows0, rows1 - rows0 + 1)
        cells = row * nx + col[seg2]
        segs = seg[seg2]
        order = np.lexsort((segs, cells))
        cells, segs = cells[order], segs[order]
        start = np.searchsorted(cells, np.arange(nx * ny + 1)).astype(np.int64)
        return cls(pts, progress, float(threshold), origin, float(cell), int(nx), int(ny), start, segs)

    def _segment_distance(self, p: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances of points p (Q, 2) to segments ``seg`` (Q,), and the segment parameter t in [0, 1]."""
        a, b = self.points[seg], self.points[seg + 1]
        d = b - a
        t = np.clip(np.einsum("qc,qc->q", p - a, d) / np.einsum("qc,qc->q", d, d), 0.0, 1.0)
        return np.hypot(*(p - (a + t[:, None] * d)).T), t

    def beyond(self, points: np.ndarray) -> np.ndarray:
        """(Q,) bool: distance from each point (Q, 2) to the polyline > threshold."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        ix = np.floor((points[:, 0] - self.origin[0]) / self.cell).astype(np.int64)
        iy = np.floor((points[:, 1] - self.origin[1]) / self.cell).astype(np.int64)
        ok = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        cells = np.where(ok, iy * self.nx + ix, 0)
        start = np.where(ok, self.cell_start[cells], 0)
        stop = np.where(ok, self.cell_start[cells + 1], 0)
        q, pos = _expand_ranges(start, stop - start)
        out = np.ones(len(points), dtype=bool)
        if len(q):
            dist, _ = self._segment_distance(points[q], self.cell_seg[pos])
            close = np.zeros(len(points), dtype=bool)
            close[q[dist <= self.threshold]] = True
            out &= ~close
        return out

    def project(self, points: np.ndarray) -> np.ndarray:
        """(Q,) arc length of the nearest polyline point (first nearest segment on ties), metres."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        ns = len(self.points) - 1
        if ns < 1:
            return np.zeros(len(points))
        q = np.repeat(np.arange(len(points)), ns)
        seg = np.tile(np.arange(ns), len(points))
        dist, t = self._segment_distance(points[q], seg)
        dist, t = dist.reshape(-1, ns), t.reshape(-1, ns)
        best = np.argmin(dist, axis=1)
        seg_len = np.diff(self.progress)
        return self.progress[best] + t[np.arange(len(points)), best] * seg_len[best]
