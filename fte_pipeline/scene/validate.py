"""Structural and numeric checks of a canonical :class:`~fte_pipeline.scene.datatypes.Scene`.

:func:`validate_scene` returns every problem found, each naming the scene token and the dotted
field (``ego.future_poses``, ``map.lane_successors``, ...), so a stage can record it as a
``Failure`` instead of writing a broken row.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from fte_pipeline.scene.datatypes import (
    COMMANDS,
    NUM_AGENT_STEPS,
    NUM_FUTURE,
    NUM_HISTORY,
    OBJECT_TYPES,
    TRAFFIC_LIGHT_TIMES,
    MapLayer,
    Ragged,
    Scene,
)

COMMAND_SOURCES = ("log", "route", "gt_future")
ROUTE_SOURCES = ("map", "gt_future")
_TOKEN = re.compile(r"^[0-9a-f]{16}$")


@dataclass
class Problem:
    """One defect of one scene."""

    scene: str
    field: str
    message: str

    def __str__(self) -> str:
        return f"scene={self.scene} field={self.field}: {self.message}"


class _Checker:
    def __init__(self, token: str):
        self.token = token
        self.problems: list[Problem] = []

    def fail(self, field: str, message: str) -> None:
        self.problems.append(Problem(self.token, field, message))

    def array(self, field: str, value, shape: tuple, kind: str | None = None, finite: bool = False) -> bool:
        """Checks type, shape (None = any size), dtype kind and finiteness; True if usable."""
        if not isinstance(value, np.ndarray):
            self.fail(field, f"expected a numpy array, got {type(value).__name__}")
            return False
        if len(value.shape) != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape)):
            self.fail(field, f"shape {value.shape}, expected {tuple('*' if s is None else s for s in shape)}")
            return False
        if kind is not None and value.dtype.kind not in kind:
            self.fail(field, f"dtype {value.dtype}, expected kind {kind!r}")
            return False
        if finite and value.dtype.kind == "f" and not np.isfinite(value).all():
            bad = np.argwhere(~np.isfinite(value))[0].tolist()
            self.fail(field, f"non-finite value at index {bad}")
            return False
        return True

    def ragged(self, field: str, r: Ragged, n: int, item_shape: tuple, kind: str) -> bool:
        if not self.array(field + ".offsets", r.offsets, (n + 1,), "i"):
            return False
        if not self.array(field + ".values", r.values, (None,) + item_shape, kind, finite=True):
            return False
        if r.offsets[0] != 0 or r.offsets[-1] != len(r.values) or np.any(np.diff(r.offsets) < 0):
            self.fail(field, f"offsets not monotone from 0 to {len(r.values)}")
            return False
        return True


def validate_scene(scene: Scene) -> list[Problem]:
    """Every problem of ``scene`` (empty when it is well-formed)."""
    c = _Checker(str(scene.token))
    if not isinstance(scene.token, str) or not _TOKEN.match(scene.token):
        c.fail("token", f"{scene.token!r} is not 16 lowercase hex characters")
    for name in ("log_id", "source", "map_location", "license"):
        if not isinstance(getattr(scene, name), str) or not getattr(scene, name):
            c.fail(name, "must be a non-empty string")
    if not isinstance(scene.timestamp_us, int):
        c.fail("timestamp_us", f"expected int, got {type(scene.timestamp_us).__name__}")

    e = scene.ego
    if c.array("ego.history_poses", e.history_poses, (NUM_HISTORY, 3), "f", finite=True) and np.abs(e.history_poses[-1]).max() > 1e-6:
        c.fail("ego.history_poses", f"last history pose {e.history_poses[-1].tolist()} is not the origin")
    c.array("ego.history_velocities", e.history_velocities, (NUM_HISTORY, 2), "f", finite=True)
    c.array("ego.history_accelerations", e.history_accelerations, (NUM_HISTORY, 2), "f", finite=True)
    c.array("ego.history_valid", e.history_valid, (NUM_HISTORY,), "b")
    c.array("ego.future_poses", e.future_poses, (NUM_FUTURE, 3), "f", finite=True)
    c.array("ego.global_pose", e.global_pose, (3,), "f", finite=True)
    if c.array("ego.size", e.size, (3,), "f", finite=True) and np.any(e.size <= 0):
        c.fail("ego.size", f"non-positive size {e.size.tolist()}")
    if c.array("ego.command", e.command, (len(COMMANDS),), "iu") and not (e.command.sum() == 1 and set(np.unique(e.command)) <= {0, 1}):
        c.fail("ego.command", f"{e.command.tolist()} is not one-hot")
    if e.command_source not in COMMAND_SOURCES:
        c.fail("ego.command_source", f"{e.command_source!r} not in {COMMAND_SOURCES}")

    a = scene.agents
    n = len(a.ids) if isinstance(a.ids, np.ndarray) else -1
    ok = c.array("agents.ids", a.ids, (n,), "OU")
    ok &= c.array("agents.types", a.types, (n,), "OU")
    ok &= c.array("agents.sizes", a.sizes, (n, 3), "f", finite=True)
    ok &= c.array("agents.poses", a.poses, (n, NUM_AGENT_STEPS, 3), "f", finite=True)
    ok &= c.array("agents.velocities", a.velocities, (n, NUM_AGENT_STEPS, 2), "f", finite=True)
    ok &= c.array("agents.valid", a.valid, (n, NUM_AGENT_STEPS), "b")
    if ok and n > 0:
        bad = np.flatnonzero((a.sizes <= 0).any(axis=1))
        if len(bad):
            c.fail("agents.sizes", f"agent {a.ids[bad[0]]} has non-positive size {a.sizes[bad[0]].tolist()}")
        unknown = sorted({str(t) for t in a.types} - set(OBJECT_TYPES))
        if unknown:
            c.fail("agents.types", f"unknown types {unknown}")
        if len(set(a.ids.tolist())) != n:
            c.fail("agents.ids", "duplicate agent ids")

    m = scene.map
    nl = len(m.lane_ids) if isinstance(m.lane_ids, np.ndarray) else -1
    c.array("map.lane_ids", m.lane_ids, (nl,), "OU")
    c.ragged("map.lane_centerlines", m.lane_centerlines, nl, (2,), "f")
    c.ragged("map.lane_polygons", m.lane_polygons, nl, (2,), "f")
    c.array("map.lane_is_intersection", m.lane_is_intersection, (nl,), "b")
    for name in ("lane_types", "lane_left_marks", "lane_right_marks"):
        c.array(f"map.{name}", getattr(m, name), (nl,), "OU")
    for name in ("lane_successors", "lane_predecessors"):
        r = getattr(m, name)
        if c.ragged(f"map.{name}", r, nl, (), "i") and len(r.values) and (r.values.min() < 0 or r.values.max() >= nl):
            c.fail(f"map.{name}", f"lane index out of range [0, {nl})")
    for name in ("lane_left_neighbors", "lane_right_neighbors"):
        v = getattr(m, name)
        if c.array(f"map.{name}", v, (nl,), "i") and len(v) and (v.min() < -1 or v.max() >= nl):
            c.fail(f"map.{name}", f"lane index out of range [-1, {nl})")
    if c.array("map.lane_speed_limits", m.lane_speed_limits, (nl,), "f") and np.any(m.lane_speed_limits <= 0):
        c.fail("map.lane_speed_limits", "speed limits must be positive (NaN where unknown)")
    na = len(m.area_ids) if isinstance(m.area_ids, np.ndarray) else -1
    c.array("map.area_ids", m.area_ids, (na,), "OU")
    if c.array("map.area_layers", m.area_layers, (na,), "i") and len(m.area_layers):
        if not np.isin(m.area_layers, [int(layer) for layer in MapLayer]).all():
            c.fail("map.area_layers", "unknown MapLayer value")
    if c.ragged("map.area_polygons", m.area_polygons, na, (2,), "f") and len(m.area_polygons) and m.area_polygons.lengths().min() < 3:
        c.fail("map.area_polygons", "a polygon has fewer than 3 points")
    nh = len(m.area_holes) if isinstance(m.area_holes.offsets, np.ndarray) else 0
    c.ragged("map.area_holes", m.area_holes, nh, (2,), "f")
    if c.array("map.area_hole_owner", m.area_hole_owner, (nh,), "i") and nh and (m.area_hole_owner.min() < 0 or m.area_hole_owner.max() >= na):
        c.fail("map.area_hole_owner", f"area index out of range [0, {na})")

    r = scene.route
    if r.source not in ROUTE_SOURCES:
        c.fail("route.source", f"{r.source!r} not in {ROUTE_SOURCES}")
    c.array("route.lane_ids", r.lane_ids, (None,), "OU")
    c.array("route.centerline", r.centerline, (None, 3), "f", finite=True)

    t = scene.traffic_lights
    nt = len(t.lane_ids) if isinstance(t.lane_ids, np.ndarray) else -1
    c.array("traffic_lights.lane_ids", t.lane_ids, (nt,), "OU")
    c.array("traffic_lights.is_red", t.is_red, (nt, len(TRAFFIC_LIGHT_TIMES)), "b")

    cam = scene.camera
    if cam is not None:
        if not isinstance(cam.jpeg, bytes) or not cam.jpeg.startswith(b"\xff\xd8"):
            c.fail("camera.jpeg", "not JPEG bytes")
        c.array("camera.intrinsics", cam.intrinsics, (3, 3), "f", finite=True)
        c.array("camera.sensor2ego", cam.sensor2ego, (4, 4), "f", finite=True)
        if cam.width <= 0 or cam.height <= 0:
            c.fail("camera.width", f"bad image size {cam.width}x{cam.height}")
    return c.problems
