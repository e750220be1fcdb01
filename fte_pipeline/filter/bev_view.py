"""A fast bird's-eye raster of a scene for VLMs, for scenes without a camera image (cv2, PNG bytes).

The picture is ego-up: the ego rear axle sits at ``ego_row`` of the image, x (forward) points up and y
(left) points left, ``meters_per_pixel`` metres per pixel. Layers, back to front: off-road (black),
drivable areas (dark grey), lane surfaces (grey; intersection lanes bluish), crosswalks (light stripes'
colour), lane boundaries drawn by their mark type (white / yellow, solid or dashed, double lines thicker;
unmarked or unknown boundaries are not drawn), lane centrelines (thin), connectors with a traffic light
(red / green at t0), objects at t0 as boxes (vehicles blue, pedestrians orange, cyclists green, static
objects grey), and the ego as a red box with a white heading tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, MapLayer, Scene

# BGR colours.
_BACKGROUND = (20, 20, 20)
_DRIVABLE = (70, 70, 70)
_LANE = (100, 100, 100)
_INTERSECTION_LANE = (125, 105, 95)
_CROSSWALK = (150, 150, 150)
_CENTERLINE = (135, 135, 135)
_WHITE = (235, 235, 235)
_YELLOW = (0, 200, 240)
_RED = (40, 40, 230)
_GREEN = (60, 200, 60)
_EGO = (0, 0, 255)
_OBJECT_COLOURS = {
    "vehicle": (230, 140, 40),
    "pedestrian": (0, 150, 255),
    "bicycle": (60, 220, 60),
}
_STATIC = (170, 170, 170)


@dataclass
class BevParams:
    """Raster geometry: ``size`` pixels square, ``meters_per_pixel``, ego rear axle at row ``ego_row`` (0..1)."""

    size: int = 448
    meters_per_pixel: float = 0.18
    ego_row: float = 0.72


def _to_px(xy: np.ndarray, p: BevParams) -> np.ndarray:
    """(n, 2) ego-frame metres -> (n, 2) int32 pixel (col, row), fixed-point free (rounded)."""
    col = p.size / 2 - xy[:, 1] / p.meters_per_pixel
    row = p.size * p.ego_row - xy[:, 0] / p.meters_per_pixel
    return np.round(np.stack([col, row], axis=1)).astype(np.int32)


def _boxes(centres: np.ndarray, headings: np.ndarray, lengths: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """(n, 4, 2) corners of oriented boxes."""
    unit = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]])
    local = unit[None] * np.stack([lengths, widths], axis=1)[:, None, :]
    c, s = np.cos(headings)[:, None], np.sin(headings)[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y], axis=-1) + centres[:, None, :]


def _offset(line: np.ndarray, distance: float) -> np.ndarray:
    """(n, 2) polyline shifted ``distance`` metres to its left (negative: right)."""
    d = np.gradient(line, axis=0) if len(line) > 1 else np.array([[1.0, 0.0]])
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(norm, 1e-9)
    return line + distance * normal


def _half_width(ring: np.ndarray, centerline: np.ndarray) -> float:
    """Lane half width from its polygon area / centreline length (1.75 m when unknown), clamped to 1..2.5 m."""
    length = float(np.linalg.norm(np.diff(centerline, axis=0), axis=1).sum()) if len(centerline) > 1 else 0.0
    if len(ring) < 3 or length < 1.0:
        return 1.75
    x, y = ring[:, 0], ring[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    return float(np.clip(area / length / 2.0, 1.0, 2.5))


def _dashes(line: np.ndarray, dash_m: float = 3.0) -> list[np.ndarray]:
    """Pieces of ``line`` for a dashed stroke: alternately ``dash_m`` on and off along its arc length."""
    if len(line) < 2:
        return []
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    if s[-1] <= 0:
        return []
    marks = np.arange(0.0, s[-1], dash_m)
    pts = np.stack([np.interp(marks, s, line[:, 0]), np.interp(marks, s, line[:, 1])], axis=1)
    return [pts[i : i + 2] for i in range(0, len(pts) - 1, 2)]


def _draw_mark(img: np.ndarray, line: np.ndarray, mark: str, p: BevParams) -> None:
    words = str(mark).upper().split("_")
    if not any(w in ("SOLID", "DASH", "DASHED", "BROKEN", "DOTTED") for w in words):
        return
    colour = _YELLOW if "YELLOW" in words else _WHITE
    thickness = 2 if "DOUBLE" in words else 1
    if "SOLID" in words:
        cv2.polylines(img, [_to_px(line, p)], False, colour, thickness, cv2.LINE_AA)
    else:
        pieces = [_to_px(piece, p) for piece in _dashes(line)]
        if pieces:
            cv2.polylines(img, pieces, False, colour, thickness, cv2.LINE_AA)


def render_bev(scene: Scene, params: BevParams | None = None) -> np.ndarray:
    """(size, size, 3) uint8 BGR raster of the scene at t0 (see the module docstring)."""
    p = params or BevParams()
    img = np.full((p.size, p.size, 3), _BACKGROUND, dtype=np.uint8)
    m = scene.map

    def fill(rings: list[np.ndarray], colour) -> None:
        for ring in rings:  # one call per polygon: overlapping polygons must not cancel out (even-odd fill)
            if len(ring) >= 3:
                cv2.fillPoly(img, [_to_px(ring, p)], colour, cv2.LINE_AA)

    drivable = m.areas_of(MapLayer.ROADBLOCK, MapLayer.INTERSECTION, MapLayer.CARPARK_AREA, MapLayer.DRIVABLE_AREA)
    fill([m.area_polygons[int(i)] for i in drivable], _DRIVABLE)
    holes = [m.area_holes[j] for j in range(len(m.area_holes)) if np.isin(m.area_hole_owner[j], drivable)]
    fill(holes, _BACKGROUND)
    lanes = range(m.num_lanes)
    fill([m.lane_polygons[i] for i in lanes if not m.lane_is_intersection[i]], _LANE)
    fill([m.lane_polygons[i] for i in lanes if m.lane_is_intersection[i]], _INTERSECTION_LANE)
    fill([m.area_polygons[int(i)] for i in m.areas_of(MapLayer.CROSSWALK)], _CROSSWALK)

    centerlines = [m.lane_centerlines[i] for i in lanes]
    for i, line in enumerate(centerlines):
        if len(line) < 2:
            continue
        half = _half_width(m.lane_polygons[i], line)
        _draw_mark(img, _offset(line, half), m.lane_left_marks[i], p)
        _draw_mark(img, _offset(line, -half), m.lane_right_marks[i], p)
    cv2.polylines(img, [_to_px(c, p) for c in centerlines if len(c) >= 2], False, _CENTERLINE, 1, cv2.LINE_AA)

    tl = scene.traffic_lights
    if len(tl.lane_ids):
        index = m.lane_index()
        for lane_id, red in zip(tl.lane_ids, tl.is_red[:, 0]):
            i = index.get(str(lane_id))
            if i is not None and len(centerlines[i]) >= 2:
                cv2.polylines(img, [_to_px(centerlines[i], p)], False, _RED if red else _GREEN, 3, cv2.LINE_AA)

    agents = scene.agents
    if len(agents):
        valid = agents.valid[:, AGENT_T0_INDEX]
        pose = agents.poses[valid, AGENT_T0_INDEX]
        corners = _boxes(pose[:, :2], pose[:, 2], agents.sizes[valid, 0], agents.sizes[valid, 1])
        for box, kind in zip(corners, agents.types[valid]):
            cv2.fillPoly(img, [_to_px(box, p)], _OBJECT_COLOURS.get(str(kind), _STATIC), cv2.LINE_AA)

    ego = scene.ego
    centre = np.array([[ego.rear_axle_to_center, 0.0]])
    box = _boxes(centre, np.zeros(1), ego.size[:1], ego.size[1:2])[0]
    cv2.fillPoly(img, [_to_px(box, p)], _EGO, cv2.LINE_AA)
    tick = np.array([[ego.rear_axle_to_center, 0.0], [ego.rear_axle_to_center + 0.5 * ego.size[0], 0.0]])
    cv2.polylines(img, [_to_px(tick, p)], False, _WHITE, 2, cv2.LINE_AA)
    return img


def bev_png(scene: Scene, params: BevParams | None = None) -> bytes:
    """The BEV raster encoded as PNG bytes (deterministic for a given scene)."""
    ok, buf = cv2.imencode(".png", render_bev(scene, params))
    if not ok:
        raise ValueError(f"scene {scene.token}: PNG encoding of the BEV view failed")
    return buf.tobytes()
