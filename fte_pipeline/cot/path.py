"""The sample's swept path: the ego box moved along one (8, 3) trajectory, and a path-aligned frame.

Everything is in the NAVSIM ego rear-axle frame at t0 (x forward, y left; metres, radians, seconds).
The trajectory is densified to the 0.1 s agent grid from t0 (0, 0, 0) to 4.0 s; the path frame is the
polyline of the ego box centres, extended straight backwards and forwards so that objects just behind
the start or beyond the end still project onto it. A point's path coordinates are ``s`` (metres along
the path from the box centre at t0, negative behind it) and ``lateral`` (metres, positive to the left).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scene.datatypes import AGENT_DT, EGO_FUTURE_TIMES, MapData, Scene

#: Dense path times, seconds: 0.0 ... 4.0 at the agent grid step.
PATH_TIMES = np.round(np.arange(0, int(round(EGO_FUTURE_TIMES[-1] / AGENT_DT)) + 1) * AGENT_DT, 6)
#: How far the path frame is extended straight behind the start and beyond the end, metres.
EXTENSION_M = 30.0


def densify(poses: np.ndarray) -> np.ndarray:
    """(8, 3) poses at 0.5 ... 4.0 s -> (41, 3) poses at ``PATH_TIMES``, starting at (0, 0, 0).

    Positions are interpolated linearly; headings are unwrapped first.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (len(EGO_FUTURE_TIMES), 3) or not np.all(np.isfinite(poses)):
        raise ValueError(f"poses must be a finite (8, 3) array, got shape {poses.shape}")
    times = np.concatenate([[0.0], EGO_FUTURE_TIMES])
    full = np.vstack([np.zeros(3), poses])
    heading = np.unwrap(full[:, 2])
    out = np.stack([np.interp(PATH_TIMES, times, full[:, k]) for k in (0, 1)] + [np.interp(PATH_TIMES, times, heading)], axis=-1)
    return out


@dataclass
class PathProjection:
    """Path coordinates of (..., ) points.

    Attributes:
        s: (...,) metres along the path (0 at the t0 box centre, negative behind).
        lateral: (...,) signed metres, positive left of the path.
        heading: (...,) path heading at the projection, radians.
    """

    s: np.ndarray
    lateral: np.ndarray
    heading: np.ndarray


@dataclass
class SweptPath:
    """The ego box swept along one trajectory.

    Attributes:
        poses: (41, 3) rear-axle poses at ``PATH_TIMES``.
        centers: (41, 2) box centres at ``PATH_TIMES``.
        s_at_time: (41,) arc length of the box centre at each time, metres (0 at t0).
        half_length, half_width: ego box half extents, metres.
        polyline: (P, 2) extended centre polyline used for projection; ``polyline_s`` (P,) its arc length.
    """

    poses: np.ndarray
    centers: np.ndarray
    s_at_time: np.ndarray
    half_length: float
    half_width: float
    polyline: np.ndarray
    polyline_s: np.ndarray

    @classmethod
    def build(cls, poses: np.ndarray, length: float, width: float, rear_axle_to_center: float) -> "SweptPath":
        dense = densify(poses)
        centers = dense[:, :2] + rear_axle_to_center * np.stack([np.cos(dense[:, 2]), np.sin(dense[:, 2])], axis=-1)
        step = np.linalg.norm(np.diff(centers, axis=0), axis=-1)
        s_at_time = np.concatenate([[0.0], np.cumsum(step)])
        # Keep distinct points only (a standing ego gives repeated centres), then extend straight at both ends.
        keep = np.concatenate([[True], step > 1e-3])
        pts = centers[keep]
        start_dir = np.array([np.cos(dense[0, 2]), np.sin(dense[0, 2])])
        end_dir = np.array([np.cos(dense[-1, 2]), np.sin(dense[-1, 2])])
        polyline = np.vstack([pts[0] - EXTENSION_M * start_dir, pts, pts[-1] + EXTENSION_M * end_dir])
        seg = np.linalg.norm(np.diff(polyline, axis=0), axis=-1)
        polyline_s = np.concatenate([[0.0], np.cumsum(seg)]) - EXTENSION_M
        return cls(dense, centers, s_at_time, 0.5 * float(length), 0.5 * float(width), polyline, polyline_s)

    @classmethod
    def of_scene(cls, scene: Scene, poses: np.ndarray) -> "SweptPath":
        size = scene.ego.size
        return cls.build(poses, float(size[0]), float(size[1]), float(scene.ego.rear_axle_to_center))

    @property
    def length(self) -> float:
        """Metres travelled by the box centre over the 4 s."""
        return float(self.s_at_time[-1])

    def project(self, points: np.ndarray) -> PathProjection:
        """Projects (..., 2) points onto the extended centre polyline (nearest segment)."""
        points = np.asarray(points, dtype=np.float64)
        flat = points.reshape(-1, 2)
        a, b = self.polyline[:-1], self.polyline[1:]
        ab = b - a
        seg_len2 = np.maximum(np.einsum("kd,kd->k", ab, ab), 1e-12)
        ap = flat[:, None, :] - a[None, :, :]
        u = np.clip(np.einsum("nkd,kd->nk", ap, ab) / seg_len2, 0.0, 1.0)
        foot = a[None] + u[..., None] * ab[None]
        dist2 = np.einsum("nkd,nkd->nk", flat[:, None] - foot, flat[:, None] - foot)
        k = np.argmin(dist2, axis=1) if len(flat) else np.zeros(0, dtype=np.int64)
        rows = np.arange(len(flat))
        seg_len = np.sqrt(seg_len2[k])
        s = self.polyline_s[k] + u[rows, k] * seg_len
        cross = ab[k, 0] * ap[rows, k, 1] - ab[k, 1] * ap[rows, k, 0]
        lateral = np.sign(cross) * np.sqrt(dist2[rows, k])
        heading = np.arctan2(ab[k, 1], ab[k, 0])
        shape = points.shape[:-1]
        return PathProjection(s.reshape(shape), lateral.reshape(shape), heading.reshape(shape))


def box_corners(centers: np.ndarray, headings: np.ndarray, lengths: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """(..., 4, 2) corners of boxes with (..., 2) centres, (...,) headings and (...,) lengths / widths."""
    c, s = np.cos(headings), np.sin(headings)
    hl, hw = 0.5 * np.asarray(lengths), 0.5 * np.asarray(widths)
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
    dx = signs[:, 0] * hl[..., None]
    dy = signs[:, 1] * hw[..., None]
    x = centers[..., None, 0] + c[..., None] * dx - s[..., None] * dy
    y = centers[..., None, 1] + s[..., None] * dx + c[..., None] * dy
    return np.stack([x, y], axis=-1)


@dataclass
class LaneTrack:
    """The lanes the path drives in.

    Attributes:
        lane_at_time: (41,) int64 index into the map's lanes per ``PATH_TIMES`` step, -1 where none matched.
        sequence: distinct consecutive matched lane indices, in driving order.
    """

    lane_at_time: np.ndarray
    sequence: list[int]


def match_lanes(map_data: MapData, poses: np.ndarray, max_distance: float = 2.0, max_heading: float = 0.8) -> LaneTrack:
    """Assigns each (41, 3) rear-axle pose the lane whose centreline is nearest and aligned.

    A lane matches when its centreline is within ``max_distance`` metres and its local direction within
    ``max_heading`` radians of the pose heading; among matches the smallest ``distance + 2 * |heading error|``
    wins. Vectorized over every centreline segment of the crop.
    """
    n = len(poses)
    lines = map_data.lane_centerlines
    lengths = lines.lengths()
    if map_data.num_lanes == 0 or len(lines.values) < 2:
        return LaneTrack(np.full(n, -1, dtype=np.int64), [])
    owner = np.repeat(np.arange(len(lengths)), lengths)
    values = lines.values
    # segment j joins point j and j + 1 when both belong to the same lane
    same = owner[:-1] == owner[1:]
    a, b, seg_lane = values[:-1][same], values[1:][same], owner[:-1][same]
    if len(a) == 0:
        return LaneTrack(np.full(n, -1, dtype=np.int64), [])
    ab = b - a
    seg_len2 = np.maximum(np.einsum("kd,kd->k", ab, ab), 1e-12)
    ap = poses[:, None, :2] - a[None]
    u = np.clip(np.einsum("nkd,kd->nk", ap, ab) / seg_len2, 0.0, 1.0)
    foot = a[None] + u[..., None] * ab[None]
    dist = np.linalg.norm(poses[:, None, :2] - foot, axis=-1)
    seg_heading = np.arctan2(ab[:, 1], ab[:, 0])
    herr = np.abs(wrap_angle(poses[:, None, 2] - seg_heading[None]))
    cost = np.where((dist <= max_distance) & (herr <= max_heading), dist + 2.0 * herr, np.inf)
    best = np.argmin(cost, axis=1)
    ok = np.isfinite(cost[np.arange(n), best])
    lane_at_time = np.where(ok, seg_lane[best], -1).astype(np.int64)
    sequence: list[int] = []
    for lane in lane_at_time:
        if lane >= 0 and (not sequence or sequence[-1] != lane):
            sequence.append(int(lane))
    return LaneTrack(lane_at_time, sequence)
