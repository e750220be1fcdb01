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

from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, MapData, MapLayer, Ragged, Scene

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


def _ragged_next_prev(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For V ragged values: (item index, next index, previous index), next/previous clamped inside each item."""
    lengths = np.diff(offsets)
    item = np.repeat(np.arange(len(lengths)), lengths)
    idx = np.arange(int(offsets[-1]))
    return item, np.minimum(idx + 1, offsets[1:][item] - 1), np.maximum(idx - 1, offsets[:-1][item])


def lane_boundaries(m: MapData) -> tuple[np.ndarray, np.ndarray]:
    """(V, 2) left and right boundary points of every lane centreline point, vectorised over all lanes.

    Each lane's half width is its polygon area / centreline length / 2 (1.75 m when the polygon or the
    centreline is degenerate), clamped to 1..2.5 m; boundaries are the centreline shifted along its normal.
    """
    pts, off = m.lane_centerlines.values, m.lane_centerlines.offsets
    num = len(off) - 1
    half = np.full(num, 1.75)
    if len(pts) == 0:
        return pts.copy(), pts.copy()
    item, nxt, prv = _ragged_next_prev(off)
    seg = np.linalg.norm(pts[nxt] - pts, axis=1)  # 0 at each lane's last point
    length = np.bincount(item, weights=seg, minlength=num)
    ring, roff = m.lane_polygons.values, m.lane_polygons.offsets
    if len(ring):
        ring_item, _, _ = _ragged_next_prev(roff)
        lengths = np.diff(roff)
        after = np.arange(len(ring)) + 1
        after[roff[1:][lengths > 0] - 1] = roff[:-1][lengths > 0]  # wrap to the ring's first point
        cross = ring[:, 0] * ring[after, 1] - ring[:, 1] * ring[after, 0]
        area = 0.5 * np.abs(np.bincount(ring_item, weights=cross, minlength=num))
        ok = (lengths >= 3) & (length >= 1.0)
        half[ok] = np.clip(area[ok] / length[ok] / 2.0, 1.0, 2.5)
    d = pts[nxt] - pts[prv]
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    shift = half[item][:, None] * normal
    return pts + shift, pts - shift


def _dashes(line: np.ndarray, dash_m: float = 3.0) -> np.ndarray:
    """(k, 2, 2) pieces of ``line`` for a dashed stroke: alternately ``dash_m`` on and off along its arc length."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    marks = np.arange(0.0, s[-1], dash_m)
    k = len(marks) // 2
    pts = np.stack([np.interp(marks[: 2 * k], s, line[:, 0]), np.interp(marks[: 2 * k], s, line[:, 1])], axis=1)
    return pts.reshape(k, 2, 2)


def _draw_mark(img: np.ndarray, line: np.ndarray, mark: str, p: BevParams) -> None:
    words = str(mark).upper().split("_")
    if not any(w in ("SOLID", "DASH", "DASHED", "BROKEN", "DOTTED") for w in words):
        return
    colour = _YELLOW if "YELLOW" in words else _WHITE
    thickness = 2 if "DOUBLE" in words else 1
    if "SOLID" in words:
        cv2.polylines(img, [_to_px(line, p)], False, colour, thickness, cv2.LINE_AA)
    else:
        pieces = _dashes(line)
        if len(pieces):
            cv2.polylines(img, list(_to_px(pieces.reshape(-1, 2), p).reshape(-1, 2, 2)), False, colour, thickness, cv2.LINE_AA)


def render_bev(scene: Scene, params: BevParams | None = None) -> np.ndarray:
    """(size, size, 3) uint8 BGR raster of the scene at t0 (see the module docstring)."""
    p = params or BevParams()
    img = np.full((p.size, p.size, 3), _BACKGROUND, dtype=np.uint8)
    m = scene.map

    def pixels(r: Ragged) -> list[np.ndarray]:
        """Every item of a ragged (n_i, 2) array in pixels, converted in one call."""
        px = _to_px(r.values, p) if len(r.values) else np.zeros((0, 2), np.int32)
        return [px[r.offsets[i] : r.offsets[i + 1]] for i in range(len(r))]

    def fill(rings: list[np.ndarray], colour) -> None:
        for ring in rings:  # one call per polygon: overlapping polygons must not cancel out (even-odd fill)
            if len(ring) >= 3:
                cv2.fillPoly(img, [ring], colour, cv2.LINE_AA)

    areas, holes, lane_rings = pixels(m.area_polygons), pixels(m.area_holes), pixels(m.lane_polygons)
    drivable = m.areas_of(MapLayer.ROADBLOCK, MapLayer.INTERSECTION, MapLayer.CARPARK_AREA, MapLayer.DRIVABLE_AREA)
    fill([areas[int(i)] for i in drivable], _DRIVABLE)
    fill([holes[j] for j in np.flatnonzero(np.isin(m.area_hole_owner, drivable))], _BACKGROUND)
    lanes = range(m.num_lanes)
    fill([lane_rings[i] for i in lanes if not m.lane_is_intersection[i]], _LANE)
    fill([lane_rings[i] for i in lanes if m.lane_is_intersection[i]], _INTERSECTION_LANE)
    fill([areas[int(i)] for i in m.areas_of(MapLayer.CROSSWALK)], _CROSSWALK)

    centerlines = pixels(m.lane_centerlines)
    left, right = lane_boundaries(m)
    off = m.lane_centerlines.offsets
    half = p.size // 2
    reach = p.size * 2  # lanes wholly beyond about one raster size from its centre are skipped
    visible = [i for i in lanes if len(centerlines[i]) >= 2 and np.abs(centerlines[i] - half).min(axis=0).max() < reach]
    for i in visible:
        _draw_mark(img, left[off[i] : off[i + 1]], m.lane_left_marks[i], p)
        _draw_mark(img, right[off[i] : off[i + 1]], m.lane_right_marks[i], p)
    cv2.polylines(img, [centerlines[i] for i in visible], False, _CENTERLINE, 1, cv2.LINE_AA)

    tl = scene.traffic_lights
    if len(tl.lane_ids):
        index = m.lane_index()
        for lane_id, red in zip(tl.lane_ids, tl.is_red[:, 0]):
            i = index.get(str(lane_id))
            if i is not None and len(centerlines[i]) >= 2:
                cv2.polylines(img, [centerlines[i]], False, _RED if red else _GREEN, 3, cv2.LINE_AA)

    agents = scene.agents
    if len(agents):
        valid = agents.valid[:, AGENT_T0_INDEX]
        pose = agents.poses[valid, AGENT_T0_INDEX]
        corners = _boxes(pose[:, :2], pose[:, 2], agents.sizes[valid, 0], agents.sizes[valid, 1])
        px = _to_px(corners.reshape(-1, 2), p).reshape(-1, 4, 2)
        for box, kind in zip(px, agents.types[valid]):
            cv2.fillPoly(img, [box], _OBJECT_COLOURS.get(str(kind), _STATIC), cv2.LINE_AA)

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
