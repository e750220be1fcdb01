"""Exact 2-D predicates used by the metrics (touching counts as intersecting): vectorised numpy, and the
compiled SAT step the kernels share."""

from __future__ import annotations

import numba
import numpy as np


def _axes(poly: np.ndarray) -> np.ndarray:
    """(..., n, 2) edge normals of (..., n, 2) closed convex rings (unnormalised)."""
    d = np.roll(poly, -1, axis=-2) - poly
    return np.stack([-d[..., 1], d[..., 0]], axis=-1)


def convex_intersects(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...,) whether convex polygons a (..., n, 2) and b (..., m, 2) intersect (closed sets, SAT).

    Degenerate rings (a segment given as 2 points) are allowed: their edge normal is still tested.
    """
    axes = np.concatenate([_axes(a), _axes(b)], axis=-2)  # (..., n+m, 2)
    ax, ay = axes[..., :, None, 0], axes[..., :, None, 1]
    pa = a[..., None, :, 0] * ax + a[..., None, :, 1] * ay  # (..., n+m, n)
    pb = b[..., None, :, 0] * ax + b[..., None, :, 1] * ay
    separated = (pa.max(axis=-1) < pb.min(axis=-1)) | (pb.max(axis=-1) < pa.min(axis=-1))
    return ~separated.any(axis=-1)


@numba.njit(cache=True, inline="always")
def _separated_on_axes(a, na, b, nb, axes_of, n_axes) -> bool:
    """True if the normal of one of the first ``n_axes`` edges of ring ``axes_of`` strictly separates a and b."""
    n_pts = axes_of.shape[0]
    for i in range(n_axes):
        j = (i + 1) % n_pts
        ax = -(axes_of[j, 1] - axes_of[i, 1])
        ay = axes_of[j, 0] - axes_of[i, 0]
        amin, amax = np.inf, -np.inf
        for p in range(na):
            v = a[p, 0] * ax + a[p, 1] * ay
            amin, amax = min(amin, v), max(amax, v)
        bmin, bmax = np.inf, -np.inf
        for p in range(nb):
            v = b[p, 0] * ax + b[p, 1] * ay
            bmin, bmax = min(bmin, v), max(bmax, v)
        if amax < bmin or bmax < amin:
            return True
    return False


def segments_intersect(p1, p2, q1, q2) -> np.ndarray:
    """(...,) closed segments p1-p2 and q1-q2 (each (..., 2)) intersect (touching included)."""

    def orient(a, b, c):
        cross = (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])
        return np.sign(cross)

    def on_seg(a, b, c):  # c collinear with a-b: inside its bbox
        return (
            (np.minimum(a[..., 0], b[..., 0]) <= c[..., 0]) & (c[..., 0] <= np.maximum(a[..., 0], b[..., 0]))
            & (np.minimum(a[..., 1], b[..., 1]) <= c[..., 1]) & (c[..., 1] <= np.maximum(a[..., 1], b[..., 1]))
        )

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    proper = (d1 * d2 < 0) & (d3 * d4 < 0)
    touch = (
        ((d1 == 0) & on_seg(q1, q2, p1)) | ((d2 == 0) & on_seg(q1, q2, p2))
        | ((d3 == 0) & on_seg(p1, p2, q1)) | ((d4 == 0) & on_seg(p1, p2, q2))
    )
    return proper | touch


def points_in_convex(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(..., P) whether points (..., P, 2) lie in the closed convex CCW-or-CW ring poly (..., n, 2)."""
    a = poly[..., None, :, :]
    b = np.roll(poly, -1, axis=-2)[..., None, :, :]
    p = points[..., :, None, :]
    cr = (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (p[..., 0] - a[..., 0])
    return (cr >= 0).all(axis=-1) | (cr <= 0).all(axis=-1)


def polygon_intersects_boxes(ring: np.ndarray, boxes: np.ndarray, ring_index=None) -> np.ndarray:
    """(B,) whether the (possibly non-convex) simple ring (n, 2) intersects each convex box (B, 4, 2)."""
    from fte_pipeline.scoring.map_index import PolygonIndex

    ring = np.asarray(ring, dtype=np.float64)
    index = ring_index if ring_index is not None else PolygonIndex.build([[ring]])
    corner_in = index.contains_any(boxes.reshape(-1, 2)).reshape(len(boxes), 4).any(axis=1)
    vert_in = points_in_convex(np.broadcast_to(ring, (len(boxes),) + ring.shape), boxes).any(axis=1)
    r1, r2 = ring[None, :, None, :], np.roll(ring, -1, axis=0)[None, :, None, :]
    b1, b2 = boxes[:, None, :, :], np.roll(boxes, -1, axis=1)[:, None, :, :]
    cross = segments_intersect(r1, r2, b1, b2).any(axis=(1, 2))
    return corner_in | vert_in | cross
