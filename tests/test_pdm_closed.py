"""PDM-Closed follows NAVSIM v1.1 / HEAD (spec §1.5) on constructed straight-road scenes (scoring_fixtures.py):
per-step lead search in the path corridor, lateral-offset proposals, exact start projection, and proposal
selection with each version's aggregate (v1.1 counts comfort)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import shapely

from fte_pipeline.scene.datatypes import Ragged, Route
from fte_pipeline.scoring import pdm_closed
from fte_pipeline.scoring.api import ScorerConfig, scene_context
from fte_pipeline.scoring.ego_geometry import ego_coords
from fte_pipeline.scoring.metrics.evaluate import raw_metrics
from fte_pipeline.scoring.simulation import simulate
from scoring_fixtures import _rect, agent_track, make_scene

CONFIG = ScorerConfig(human_penalty_filter=False)


def _wide_road(scene):
    """The same scene with 3.5 m of drivable shoulder right of lane 0 (so a -1 m path stays on the road)."""
    area = Ragged.from_list([_rect(-60.0, 200.0, -5.25, 8.75)])
    return dataclasses.replace(scene, map=dataclasses.replace(scene.map, area_polygons=area))


def test_lead_car_entering_the_corridor_at_2s_is_followed():
    # a slow car in the next lane drifting into ours: its forecast box reaches our corridor only at t = 2 s
    car = dict(type="vehicle", **agent_track(25.0, 3.5, 4.0, -0.55))
    ctx = scene_context(make_scene("3000000000000001", agents=[car]), CONFIG)
    corridor = pdm_closed.proposal_paths(ctx, CONFIG)[0].corridor(0.0, 75.0)
    inside = shapely.intersects(corridor, shapely.polygons(ctx.forecast.corners[0]))
    assert np.flatnonzero(inside)[0] == 20 and not inside[:20].any()  # a t0-only search never sees it
    free = pdm_closed.pdm_closed_paths(scene_context(make_scene("3000000000000002"), CONFIG), CONFIG)
    refs = pdm_closed.pdm_closed_paths(ctx, CONFIG)
    for version in pdm_closed.VERSIONS:
        front = ego_coords(refs[version])[:, [0, 3], 0].max(axis=1)  # front bumper x per step
        car_rear = ctx.forecast.corners[0, :41, :, 0].min(axis=1)
        assert refs[version][-1, 0] < free[version][-1, 0] - 10.0  # brakes for it ...
        assert (front < car_rear).all()  # ... and stays behind it
        assert abs(refs[version][-1, 1]) < 1e-9


def test_slow_lead_makes_the_minus_1m_path_win():
    # a 2 m/s car overlapping the left half of our lane: the centerline and +1 m corridors hold it, the
    # -1 m corridor (y in [-2.15, -0.15]) passes it (its box starts at y = 0.3)
    car = dict(type="vehicle", **agent_track(20.0, 1.3, 2.0))
    ctx = scene_context(_wide_road(make_scene("3000000000000003", agents=[car])), CONFIG)
    v1 = pdm_closed.pdm_closed_path(ctx, CONFIG, "v1")
    assert np.allclose(v1[:, 1], -1.0) and v1[-1, 0] > 25.0  # past the car, which is at x = 28 by 4 s
    empty = pdm_closed.pdm_closed_path(scene_context(_wide_road(make_scene("3000000000000004")), CONFIG), CONFIG, "v1")
    assert np.allclose(empty[:, 1], 0.0)  # without the car the centerline wins (first in the proposal order)
    # HEAD's lane keeping (> 0.5 m off the centerline for 2 s) costs the offset paths 2/14: it stays behind
    head = pdm_closed.pdm_closed_path(ctx, CONFIG, "head")
    assert np.allclose(head[:, 1], 0.0) and head[-1, 0] < 20.0


def test_start_between_centerline_vertices_is_the_exact_projection():
    scene = make_scene("3000000000000005")
    xs = np.arange(-25.0, 200.0, 10.0)  # vertices at x = -5 and 5 around the ego: nearest-vertex would be 5 m off
    scene = dataclasses.replace(scene, route=Route(scene.route.lane_ids, np.stack([xs, 0 * xs, 0 * xs], 1), "map"))
    ctx = scene_context(scene, CONFIG)
    proposals = pdm_closed.pdm_closed_proposals(ctx, CONFIG)
    np.testing.assert_allclose(proposals[:, 0, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(proposals[::5, 0, 1], CONFIG.pdm_lateral_offsets, atol=1e-9)
    # the first step moves the start by v0 * dt = 1 m along the path
    np.testing.assert_allclose(proposals[:, 1, 0], 1.0, atol=1e-9)


def test_proposal_only_comfort_rules_out(monkeypatch):
    # two proposals on an empty road: A surges (more progress, fails v1.1 comfort), B is smooth and slower
    ctx = scene_context(make_scene("3000000000000006"), CONFIG)
    t = np.arange(41) * 0.1
    xs = (11.0 * t + np.sin(np.pi * t), 9.0 * t)
    proposals = np.stack([np.stack([x, 0 * t, 0 * t], 1) for x in xs])
    m = raw_metrics(ctx, simulate(proposals, ctx.start), CONFIG, use_history=False)
    assert m["c"].tolist() == [0.0, 1.0] and m["progress"][0] > m["progress"][1]
    assert m["nc_v1"].tolist() == m["ttc_v1"].tolist() == m["dac"].tolist() == [1.0, 1.0]
    monkeypatch.setattr(pdm_closed, "pdm_closed_proposals", lambda ctx, config: proposals)
    refs = pdm_closed.pdm_closed_paths(ctx, CONFIG)
    np.testing.assert_array_equal(refs["v1"], proposals[1])  # v1.1: 2 C / 12 outweighs the lost progress
    np.testing.assert_array_equal(refs["head"], proposals[0])  # HEAD has no C: the surge wins


def test_compiled_lead_search_geometry_equals_geos_and_numpy():
    """The lead search's compiled polygon distance equals shapely (GEOS) bit for bit on ego boxes against boxes
    and irregular lane-like rings (touching, overlapping, nested, apart), and its path interpolation numpy's."""
    rng = np.random.default_rng(5)
    zeros = 0
    for it in range(600):
        a = ego_coords(rng.uniform([-20, -20, -3.2], [20, 20, 3.2]))[:4]
        if it % 3 == 0:
            n = int(rng.integers(4, 12))
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            b = rng.uniform(-15, 15, 2) + rng.uniform(1, 8, n)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
        elif it % 3 == 1:
            b = ego_coords(rng.uniform([-20, -20, -3.2], [20, 20, 3.2]))[:4] * rng.uniform(0.3, 1.5)
        else:  # sharing an edge, or nested
            b = a.copy() + (a[1] - a[0]) if it % 2 else a * 0.5 + a.mean(axis=0) * 0.5
        want = shapely.distance(shapely.polygons(a), shapely.polygons(b))
        got = pdm_closed.polygon_distance(a, 0, 4, np.concatenate([a, b]), 4, 4 + len(b))
        assert got == want, (it, got, want)
        zeros += want == 0.0
    assert 50 < zeros < 550
    xp = np.r_[0.0, np.cumsum(rng.uniform(0.1, 3.0, 100))]
    fp = rng.normal(size=len(xp))
    x = np.r_[rng.uniform(1e-5, xp[-1], 2000), xp[1:20], xp[-1]]
    np.testing.assert_array_equal([pdm_closed._interp(v, xp, fp) for v in x], np.interp(x, xp, fp))


def test_compiled_line_locate_equals_geos():
    """``line_locate`` equals shapely's ``line_locate_point`` bit for bit: points near and far, on vertices,
    before the start and past the end, on a wiggly polyline and on one with a repeated vertex."""
    rng = np.random.default_rng(11)
    for it in range(40):
        n = int(rng.integers(2, 60))
        line = np.cumsum(rng.normal([1.0, 0.0], 0.8, (n, 2)), axis=0)
        if it % 5 == 0 and n > 3:
            line[2] = line[1]  # a zero-length segment
        pts = np.concatenate([rng.uniform(line.min(0) - 10, line.max(0) + 10, (200, 2)), line, line[:3] + 1e-12])
        want = shapely.line_locate_point(shapely.linestrings(line), shapely.points(pts))
        np.testing.assert_array_equal(pdm_closed.line_locate(line, pts), want)


def _classes(line, boxes):
    """``_corridor_classes`` of (M, n, 2) rings at one update step, with their own bounds."""
    vertices = np.ascontiguousarray(boxes.reshape(1, -1, 2))
    offsets = np.arange(0, boxes.shape[1] * len(boxes) + 1, boxes.shape[1])
    bounds = np.concatenate([boxes.min(axis=1), boxes.max(axis=1)], axis=1)
    return pdm_closed._corridor_classes(np.ascontiguousarray(line, dtype=np.float64), vertices, offsets, bounds,
                                        pdm_closed.CORRIDOR_INNER, pdm_closed.CORRIDOR_OUTER_SIDE,
                                        pdm_closed.CORRIDOR_OUTER, pdm_closed.CORRIDOR_CAP_GAP,
                                        pdm_closed.CORRIDOR_MIN_SEGMENT)[0]


def _buffered(line):
    return shapely.buffer(shapely.linestrings(line), ego_coords(np.zeros(3))[0, 1], cap_style="square")


def test_corridor_classes_agree_with_geos_where_they_decide():
    """The compiled corridor pre-test: every object it classifies in (1) or out (0) is one GEOS finds intersecting
    (not intersecting) the buffered corridor; only a band around the corridor's edge is left to GEOS (2)."""
    rng = np.random.default_rng(3)
    decided = 0
    for it in range(30):
        line = np.cumsum(rng.normal([2.0, 0.0], [0.5, 1.0], (int(rng.integers(2, 40)), 2)), axis=0)
        lo, hi = line.min(0) - 6, line.max(0) + 6
        boxes = ego_coords(rng.uniform([lo[0], lo[1], -3.2], [hi[0], hi[1], 3.2], (60, 3)))[:, :4]
        mid = boxes.mean(axis=1, keepdims=True)
        boxes = mid + (boxes - mid) * rng.uniform(0.2, 1.5, (60, 1, 1))  # pedestrians to trucks
        cls = _classes(line, boxes)
        truth = shapely.intersects(_buffered(line), shapely.polygons(boxes))
        assert (truth[cls == 1]).all() and not truth[cls == 0].any(), it
        decided += int((cls != 2).sum())
    assert decided > 0.8 * 30 * 60


def test_corridor_classes_edge_cases_agree_with_geos():
    """Constructed edge cases around each margin: boxes touching the corridor's side (at exactly half width),
    just inside / outside the side margin, around the square caps (their corners at half width x sqrt 2), on
    the inner side of sharp bends, containing the whole line, degenerate (a point, a segment), and lines with
    repeated vertices (all left to GEOS) or two vertices; every decided class agrees with GEOS, and the side rule
    decides some boxes nearer than CORRIDOR_OUTER that the cap rule alone would leave to GEOS."""
    hw = ego_coords(np.zeros(3))[0, 1]
    lines = [np.array([[0.0, 0.0], [20.0, 0.0]]),
             np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [20.0, 0.0]]),
             np.array([[0.0, 0.0], [10.0, 0.0], [12.0, 6.0], [4.0, 1.5]]),  # hairpin: inner side of a sharp bend
             np.array([[0.0, 0.0], [5.0, 0.2], [10.0, 0.0], [15.0, 0.3], [20.0, 0.0]]),
             np.c_[np.linspace(0, 20, 41), 2.0 * np.sin(np.linspace(0, 3, 41))]]
    side_decided = 0
    for line in lines:
        rings = []
        for x in np.linspace(-3.0, 23.0, 53):
            for gap in (0.0, 1e-9, 0.3 * hw, 0.95 * hw, hw - 1e-9, hw, hw + 1e-9, 1.05 * hw,
                        pdm_closed.CORRIDOR_OUTER_SIDE - 1e-6, pdm_closed.CORRIDOR_OUTER_SIDE + 1e-6,
                        np.sqrt(2) * hw, pdm_closed.CORRIDOR_OUTER + 1e-6):
                for side in (1.0, -1.0):
                    y0 = side * gap
                    rings.append([[x, y0], [x + 0.8, y0], [x + 0.8, y0 + side * 1.2], [x, y0 + side * 1.2]])
                    rings.append([[x, y0], [x, y0], [x, y0], [x, y0]])  # a point
                    rings.append([[x, y0], [x + 0.5, y0], [x + 0.5, y0], [x, y0]])  # a segment
        rings.append([[-5.0, -10.0], [30.0, -10.0], [30.0, 10.0], [-5.0, 10.0]])  # holds the whole line
        rings = np.array(rings, dtype=np.float64)
        cls = _classes(line, rings)
        truth = shapely.intersects(_buffered(line), shapely.polygons(rings))
        assert truth[cls == 1].all() and not truth[cls == 0].any()
        if np.hypot(*np.diff(line, axis=0).T).min() < pdm_closed.CORRIDOR_MIN_SEGMENT:
            assert (cls == 2).all()  # GEOS may simplify the line: every object is left to it
            continue
        assert cls[-1] == 1
        d = shapely.distance(shapely.linestrings(line), shapely.polygons(rings))
        side_decided += int(((cls == 0) & (d < pdm_closed.CORRIDOR_OUTER)).sum())
    assert side_decided > 0


def _random_corridor(rng) -> np.ndarray:
    """A scorer-like corridor centre line: :meth:`_Path.corridor_coords` of a random ~1 m spaced path (its heading
    a random walk, some sharp bends), from a random start over 10 to 75 m."""
    n = int(rng.integers(30, 120))
    heading = np.cumsum(rng.normal(0.0, rng.choice([0.01, 0.05, 0.3]), n - 1))
    step = rng.uniform(0.8, 1.2, (n - 1, 1)) * np.c_[np.cos(heading), np.sin(heading)]
    points = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    progress = np.r_[0.0, np.cumsum(np.hypot(step[:, 0], step[:, 1]))]
    path = pdm_closed._Path(points, np.r_[heading, heading[-1]], progress)
    return path.corridor_coords(float(rng.uniform(-2.0, 0.3 * progress[-1])), float(rng.uniform(10.0, 75.0)))[0]


def test_corridor_margins_hold_at_the_geos_buffer_edge():
    """The tightened margins (CORRIDOR_INNER / _OUTER_SIDE / _OUTER, their bound in pdm_closed) never contradict
    GEOS: on 60 seeded scorer-like corridors, boxes from 2 cm to 4 m wide at random headings, each with a vertex
    within 8 % of the half width of the GEOS corridor's boundary (along the sides, at the round joins and the
    square caps' corners): class 1 intersects the buffer, class 0 does not; most of them are still decided."""
    rng = np.random.default_rng(2026)
    hw = ego_coords(np.zeros(3))[0, 1]
    decided = total = 0
    for _ in range(60):
        line = _random_corridor(rng)
        edge = shapely.get_exterior_ring(_buffered(line))
        at = shapely.line_interpolate_point(edge, rng.uniform(0.0, 1.0, 400), normalized=True)
        corners = shapely.get_coordinates(edge)[:-1]
        anchor = np.concatenate([shapely.get_coordinates(at), corners[rng.integers(0, len(corners), 100)]])
        anchor += rng.normal(0.0, 1.0, anchor.shape) * rng.uniform(0.0, 0.08 * hw, (len(anchor), 1))
        size = rng.uniform(0.02, 4.0, (len(anchor), 2))
        turn = rng.uniform(-np.pi, np.pi, len(anchor))
        u = np.stack([np.cos(turn), np.sin(turn)], axis=1)
        v = np.stack([-u[:, 1], u[:, 0]], axis=1)
        local = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        boxes = anchor[:, None] + (local[None, :, :1] * size[:, None, :1]) * u[:, None] \
            + (local[None, :, 1:] * size[:, None, 1:]) * v[:, None]
        boxes = np.roll(boxes, rng.integers(0, 4), axis=1)  # the anchor vertex first or not
        cls = _classes(line, boxes)
        truth = shapely.intersects(_buffered(line), shapely.polygons(boxes))
        assert truth[cls == 1].all() and not truth[cls == 0].any()
        decided += int((cls != 2).sum())
        total += len(cls)
    assert decided > 0.6 * total


def test_corridor_objects_equal_geos_on_real_scenes():
    """On real AV2 sample scenes, each proposal path's corridor hits (compiled pre-test + GEOS in the band) equal
    GEOS on every lead candidate at every update step, and their progress equals GEOS' ``line_locate_point``."""
    from fte_pipeline.sources.registry import get_adapter
    from fte_pipeline.sources.windowing import cut_windows

    sample = Path(__file__).resolve().parents[1] / "data" / "sample" / "av2"
    if not sample.exists():
        pytest.skip("data/sample/av2 not present")
    adapter = get_adapter("av2")
    scenes = [w for item in adapter.discover(sample) for w in cut_windows(adapter.load(item))[0][::4]]
    checked = 0
    for scene in scenes:
        ctx = scene_context(scene, CONFIG)
        objects = pdm_closed._objects(ctx)
        vertices, offsets, _, lights, centroids, _, _ = objects
        n_box = len(offsets) - 1 - len(lights)
        for path in pdm_closed.proposal_paths(ctx, CONFIG):
            start = float(pdm_closed.line_locate(path.points, np.zeros((1, 2)))[0])
            hits, obj_s = pdm_closed._corridor_objects(path, start, 75.0, objects)
            corridor = path.corridor(start, 75.0)
            for u in range(len(vertices)):
                rings = [shapely.polygons(vertices[u, offsets[o]:offsets[o + 1]]) if o < n_box else lights[o - n_box]
                         for o in range(len(offsets) - 1)]
                np.testing.assert_array_equal(hits[u], shapely.intersects(corridor, rings))
                want = shapely.line_locate_point(path.line, shapely.points(centroids[u]))
                np.testing.assert_array_equal(obj_s[u][hits[u]], want[hits[u]])
                checked += int(hits[u].sum())
    assert checked > 0

def test_compiled_forecast_boxes_equal_numpy():
    """``observation._forecast_boxes`` equals the numpy expressions it replaced, bit for bit (NaN speeds too), and
    its t0-overlap test the exact SAT of ``metrics.geometry.convex_intersects`` behind the circumcircle prefilter."""
    from fte_pipeline.scoring import ego_geometry, observation
    from fte_pipeline.scoring.metrics.geometry import convex_intersects

    rng = np.random.default_rng(7)
    n, steps = 300, observation.STEPS_V1
    pose = np.c_[rng.uniform(-100, 100, (n, 2)), rng.uniform(-4, 4, n)]
    pose[3:60, :2] = rng.uniform(-6, 9, (57, 2))  # around the ego box: some touch it at t0, some do not
    speed = np.where(rng.random(n) < 0.3, 0.0, rng.uniform(0, 30, n))
    speed[:3] = np.nan
    heading = pose[:, 2] + np.where(rng.random(n) < 0.2, np.pi, 0.0)
    half_l, half_w = rng.uniform(0.2, 8, n), rng.uniform(0.2, 2, n)
    radius = np.hypot(half_l, half_w)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    ego = observation._ego_box()
    corners, centres, lo, hi, hit = observation._forecast_boxes(pose, speed, np.cos(heading), np.sin(heading), c, s,
                                                                half_l, half_w, radius, steps, ego)
    near = np.hypot(*(centres[:, 0] - ego[ego_geometry.CENTER]).T) - radius <= ego_geometry.CIRCUMRADIUS + 1.0
    assert np.array_equal(hit, near & convex_intersects(np.broadcast_to(ego[:4], (n, 4, 2)), corners[:, 0]))
    assert 0 < hit.sum() < near.sum()
    dxy = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    fx, fy, lx, ly = c * half_l, s * half_l, -s * half_w, c * half_w
    box0 = np.stack([np.stack([fx + lx, fy + ly], 1), np.stack([-fx + lx, -fy + ly], 1),
                     np.stack([-fx - lx, -fy - ly], 1), np.stack([fx - lx, fy - ly], 1)], axis=1)
    t = (np.arange(steps) // observation.FORECAST_RESOLUTION) * observation.FORECAST_RESOLUTION * 0.1
    want = pose[:, None, :2] + t[None, :, None] * dxy[:, None, :]
    np.testing.assert_array_equal(centres, want)
    np.testing.assert_array_equal(corners, want[:, :, None, :] + box0[:, None])
    np.testing.assert_array_equal(lo, np.minimum(want[:, 0], want[:, -1]) - radius[:, None])
    np.testing.assert_array_equal(hi, np.maximum(want[:, 0], want[:, -1]) + radius[:, None])


def test_unroll_in_one_call_equals_numpy_pow_per_step(monkeypatch):
    """Where numpy's pow is libm's (``NUMPY_POW_IS_LIBM``), the compiled pow of the one-call unroll equals numpy's
    bit for bit, and so do its proposals the per-step unroll's with numpy's pow between (braking for a lead car)."""
    if not pdm_closed.NUMPY_POW_IS_LIBM:
        pytest.skip("numpy's float64 power loop is not libm's on this host: the unroll runs step by step")
    rng = np.random.default_rng(2)
    v, targets = rng.uniform(0.0, 40.0, (20000, 2)), rng.uniform(0.5, 30.0, 20000)
    power, flat = np.empty(len(v)), np.zeros(0)
    pdm_closed._steps(1, 2, True, power, targets, np.zeros_like(v), v, np.zeros((len(v), 3)), 5,
                      np.zeros((0, 1, 1), bool), np.zeros((0, 1, 1)), np.zeros((1, 1, 2)), np.zeros(2, np.int64), flat,
                      flat, np.zeros((0, 1, 2)), np.zeros((0, 1)), np.zeros((0, 1)), 1.0, 1.0, 1.0, 1.0, 1.0)
    np.testing.assert_array_equal(power, (v[:, 0] / targets) ** pdm_closed.IDM_EXPONENT)
    car = dict(type="vehicle", **agent_track(25.0, 3.5, 4.0, -0.55))
    ctx = scene_context(make_scene("3000000000000007", agents=[car]), CONFIG)
    one_call = pdm_closed.pdm_closed_proposals(ctx, CONFIG)
    monkeypatch.setattr(pdm_closed, "NUMPY_POW_IS_LIBM", False)
    np.testing.assert_array_equal(pdm_closed.pdm_closed_proposals(ctx, CONFIG), one_call)


def test_compiled_path_poses_equal_numpy():
    """``_path_poses`` equals numpy's clip / interp / angle wrap (NAVSIM ``PDMPath.interpolate``) bit for bit:
    arc lengths before the start, past the end, on vertices, NaN, on paths with a zero-length segment."""
    from fte_pipeline.geometry.se2 import wrap_angle

    rng = np.random.default_rng(13)
    points = np.cumsum(rng.normal([1.0, 0.0], 0.7, (3, 80, 2)), axis=1)
    points[1, 5] = points[1, 4]  # a repeated vertex: a repeated arc length
    step = np.diff(points, axis=1)
    progress = np.concatenate([np.zeros((3, 1)), np.cumsum(np.hypot(step[..., 0], step[..., 1]), axis=1)], axis=1)
    heading = np.unwrap(rng.uniform(-np.pi, np.pi, (3, 80)), axis=1)
    s = rng.uniform(-5.0, progress[:, -1].max() + 5.0, (15, 41))
    s[5, :6], s[7, 3], s[14, 0] = progress[1, :6], np.nan, 0.0
    got = pdm_closed._path_poses(s, 5, points, heading, progress)
    for r in range(15):
        i = r // 5
        at = np.clip(s[r], 1e-5, progress[i, -1])
        want = np.stack([np.interp(at, progress[i], points[i, :, 0]), np.interp(at, progress[i], points[i, :, 1]),
                         wrap_angle(np.interp(at, progress[i], heading[i]))], axis=-1)
        np.testing.assert_array_equal(got[r], want)


def test_best_proposals_equal_proposal_scores_argmax_on_real_scenes():
    """``_best_proposals`` (one compiled ``fused.columns`` call) picks the proposal ``proposal_scores`` ranks first
    for each version, on real AV2 sample scenes' proposals, with multipliers zeroed at random, and where a NaN
    progress sends it to ``proposal_scores`` itself."""
    from fte_pipeline.scoring import fused
    from fte_pipeline.sources.registry import get_adapter
    from fte_pipeline.sources.windowing import cut_windows

    sample = Path(__file__).resolve().parents[1] / "data" / "sample" / "av2"
    if not sample.exists():
        pytest.skip("data/sample/av2 not present")
    adapter = get_adapter("av2")
    scenes = [w for item in adapter.discover(sample) for w in cut_windows(adapter.load(item))[0][::6]]
    rng = np.random.default_rng(0)
    checked = 0
    for scene in scenes:
        ctx = scene_context(scene, CONFIG)
        proposals = pdm_closed.pdm_closed_proposals(ctx, CONFIG)
        raw = fused.raw_of_references(pdm_closed._forecast_context(ctx), proposals, CONFIG, use_history=False)[1]
        variants = [raw]
        for row in (fused.NC, fused.DAC, fused.TTC, fused.NC_V1):
            zeroed = raw.copy()
            zeroed[row, rng.random(raw.shape[1]) < 0.4] = 0.0
            variants.append(zeroed)
        nan = raw.copy()
        nan[fused.PROGRESS, 3] = np.nan
        variants.append(nan)
        for table in variants:
            m = fused.raw_dict(table)
            want = tuple(int(np.argmax(pdm_closed.proposal_scores(m, CONFIG, v))) for v in ("v1", "head"))
            assert pdm_closed._best_proposals(table, CONFIG) == want
            checked += 1
    assert checked >= 12
