"""A pseudo front-camera view rendered from the map and the agents (cv2, PNG bytes), for scenes without images.

A virtual pinhole camera sits ``camera_x`` metres ahead of the rear axle at ``camera_height`` metres,
looking along +x with zero pitch and roll (camera axes: x right, y down, z forward), with a horizontal
field of view of ``fov_deg``. The ground layers (off-road, drivable areas, lane surfaces, crosswalks) are
polygons on z = 0 clipped against the near plane; lane boundaries are drawn by mark type like the BEV
(white / yellow, solid / dashed); objects at t0 are cuboids of their box size, painted far to near.
Colours follow :mod:`fte_pipeline.filter.bev_view`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fte_pipeline.filter.bev_view import _DRIVABLE, _INTERSECTION_LANE, _LANE, _OBJECT_COLOURS, _STATIC, _WHITE, _YELLOW, _boxes, _dashes, lane_boundaries
from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, MapLayer, Scene

_SKY = (200, 170, 140)
_GROUND = (45, 60, 45)
_CROSSWALK = (170, 170, 170)


@dataclass
class FrontParams:
    """Virtual camera: image ``width`` x ``height`` px, horizontal FOV (degrees), pose on the ego (metres)."""

    width: int = 640
    height: int = 360
    fov_deg: float = 90.0
    camera_x: float = 1.5
    camera_height: float = 1.5
    near_m: float = 1.0
    far_m: float = 80.0


class _Camera:
    def __init__(self, p: FrontParams):
        self.p = p
        self.f = (p.width / 2) / np.tan(np.radians(p.fov_deg) / 2)

    def depth(self, xyz: np.ndarray) -> np.ndarray:
        return xyz[:, 0] - self.p.camera_x

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """(n, 3) ego-frame points (in front of the near plane) -> (n, 2) int32 pixels."""
        z = self.depth(xyz)
        u = self.p.width / 2 + self.f * (-xyz[:, 1]) / z
        v = self.p.height / 2 + self.f * (self.p.camera_height - xyz[:, 2]) / z
        return np.round(np.clip(np.stack([u, v], axis=1), -1e5, 1e5)).astype(np.int32)

    def clip_polygon(self, ring: np.ndarray) -> np.ndarray:
        """Sutherland-Hodgman clip of a ground ring (n, 2) to depth >= near; (k, 3) points on z = 0."""
        pts = np.column_stack([ring, np.zeros(len(ring))])
        near = self.p.near_m + self.p.camera_x
        inside = pts[:, 0] >= near
        if inside.all():
            return pts
        out = []
        for i in range(len(pts)):
            a, b = pts[i], pts[(i + 1) % len(pts)]
            ia, ib = a[0] >= near, b[0] >= near
            if ia:
                out.append(a)
            if ia != ib:
                t = (near - a[0]) / (b[0] - a[0])
                out.append(a + t * (b - a))
        return np.array(out) if out else np.zeros((0, 3))

    def polyline_pieces(self, line: np.ndarray) -> list[np.ndarray]:
        """Pixel pieces of a ground polyline (n, 2) where it is in front of the near plane and within range."""
        depth = line[:, 0] - self.p.camera_x
        ok = (depth >= self.p.near_m) & (depth <= self.p.far_m)
        pieces, start = [], None
        for i, flag in enumerate(np.append(ok, False)):
            if flag and start is None:
                start = i
            elif not flag and start is not None:
                if i - start >= 2:
                    pieces.append(self.project(np.column_stack([line[start:i], np.zeros(i - start)])))
                start = None
        return pieces


def render_front(scene: Scene, params: FrontParams | None = None) -> np.ndarray:
    """(height, width, 3) uint8 BGR pseudo front view of the scene at t0 (see the module docstring)."""
    p = params or FrontParams()
    cam = _Camera(p)
    img = np.empty((p.height, p.width, 3), dtype=np.uint8)
    img[: p.height // 2] = _SKY
    img[p.height // 2 :] = _GROUND
    m = scene.map

    def ground(ring: np.ndarray, colour) -> None:
        if len(ring) < 3 or ring[:, 0].max() < p.camera_x + p.near_m or np.abs(ring).min(axis=0).max() > p.far_m * 1.5:
            return
        clipped = cam.clip_polygon(ring)
        if len(clipped) >= 3:
            cv2.fillPoly(img, [cam.project(clipped)], colour, cv2.LINE_AA)

    for i in m.areas_of(MapLayer.ROADBLOCK, MapLayer.INTERSECTION, MapLayer.CARPARK_AREA, MapLayer.DRIVABLE_AREA):
        ground(m.area_polygons[int(i)], _DRIVABLE)
    for i in range(m.num_lanes):
        ground(m.lane_polygons[i], _INTERSECTION_LANE if m.lane_is_intersection[i] else _LANE)
    for i in m.areas_of(MapLayer.CROSSWALK):
        ground(m.area_polygons[int(i)], _CROSSWALK)

    left, right = lane_boundaries(m)
    off = m.lane_centerlines.offsets
    for i in range(m.num_lanes):
        for line, mark in ((left[off[i] : off[i + 1]], m.lane_left_marks[i]), (right[off[i] : off[i + 1]], m.lane_right_marks[i])):
            words = str(mark).upper().split("_")
            if len(line) < 2 or not any(w in ("SOLID", "DASH", "DASHED", "BROKEN", "DOTTED") for w in words):
                continue
            colour = _YELLOW if "YELLOW" in words else _WHITE
            thickness = 2 if "DOUBLE" in words else 1
            pieces = [line] if "SOLID" in words else list(_dashes(line))
            for piece in pieces:
                for px in cam.polyline_pieces(piece):
                    cv2.polylines(img, [px], False, colour, thickness, cv2.LINE_AA)

    agents = scene.agents
    if len(agents):
        valid = agents.valid[:, AGENT_T0_INDEX]
        pose = agents.poses[valid, AGENT_T0_INDEX]
        sizes = agents.sizes[valid]
        footprints = _boxes(pose[:, :2], pose[:, 2], sizes[:, 0], sizes[:, 1])
        depth = pose[:, 0] - p.camera_x
        order = np.argsort(-depth, kind="stable")
        for j in order:
            corners = footprints[j]
            if corners[:, 0].min() - p.camera_x < p.near_m or depth[j] > p.far_m:
                continue
            box = np.concatenate([np.column_stack([corners, np.zeros(4)]), np.column_stack([corners, np.full(4, sizes[j, 2])])])
            px = cam.project(box)
            colour = _OBJECT_COLOURS.get(str(agents.types[valid][j]), _STATIC)
            cv2.fillConvexPoly(img, cv2.convexHull(px), colour, cv2.LINE_AA)
            top = px[4:]
            cv2.polylines(img, [top], True, tuple(int(c * 0.6) for c in colour), 1, cv2.LINE_AA)
    return img


def front_png(scene: Scene, params: FrontParams | None = None) -> bytes:
    """The pseudo front view encoded as PNG bytes (deterministic for a given scene)."""
    ok, buf = cv2.imencode(".png", render_front(scene, params))
    if not ok:
        raise ValueError(f"scene {scene.token}: PNG encoding of the pseudo front view failed")
    return buf.tobytes()
