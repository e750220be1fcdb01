"""Vectorised scorer vs the slow reference path (reference_scorer.py) on random candidates.

The reference computes comfort straight from scipy's savgol_filter, geometry with shapely, NC / TTC with the
official loop structure, and the LQR with explicit matrices and pinv, so it shares no hot-path code.

Budget-limited: the shapely reference costs ~0.1 s per rollout, so metrics are compared on 250 rollouts
(3 real AV2 scenes when data/sample is present, plus a busy synthetic scene), the map index on 23,000
points; docs/scoring.md reports a larger offline run (2,940 rollouts).
"""

from __future__ import annotations


import numpy as np
import pytest
import shapely

from fte_pipeline.scoring import simulation as sim
from fte_pipeline.scoring.api import ScorerConfig, scene_context
from fte_pipeline.scoring.map_index import PolygonIndex
from fte_pipeline.scoring.metrics.evaluate import raw_metrics
from fte_pipeline.scoring.reference_scorer import reference_raw_metrics, simulate_one
from scoring_fixtures import agent_track, make_scene, sample_av2_windows

BINARY = ("dac", "ddc", "ddc_v1", "nc", "nc_v1", "ttc", "ttc_v1", "tlc", "lk", "c", "hc")


def _busy_scene():
    agents = [
        dict(type="vehicle", **agent_track(25.0, 0.0, 4.0)),
        dict(type="vehicle", **agent_track(10.0, 3.5, 9.0)),
        dict(type="vehicle", **agent_track(60.0, 7.0, -8.0, heading=np.pi)),
        dict(type="pedestrian", size=(0.6, 0.6, 1.7), **agent_track(30.0, -3.0, 0.0, 1.2)),
        dict(type="traffic_cone", size=(0.5, 0.5, 0.8), **agent_track(18.0, 1.6, 0.0)),
        dict(type="vehicle", **agent_track(-9.0, 0.0, 13.0)),
    ]
    square = np.array([[40.0, -1.75], [60.0, -1.75], [60.0, 8.75], [40.0, 8.75]])
    return make_scene("e000000000000001", agents=agents, intersection=square, red_light_lane=True)


def _random_candidates(scene, k: int, rng: np.random.Generator) -> np.ndarray:
    gt = np.asarray(scene.ego.future_poses)
    ramp = (np.arange(1, 9) / 8)[None, :, None]
    noise = rng.normal(0, 1, (k, 1, 3)) * np.array([6.0, 3.0, 0.2]) * ramp
    wiggle = rng.normal(0, 1, (k, 8, 3)) * np.array([0.5, 0.3, 0.03])
    return gt[None] + noise + wiggle


def test_simulation_matches_matrix_reference():
    rng = np.random.default_rng(0)
    scene = _busy_scene()
    ctx = scene_context(scene)
    cands = _random_candidates(scene, 40, rng)
    ref = sim.interpolate_poses(cands, ctx.start[:3])  # LQR: 40 rollouts (the matrix reference is slow)
    fast = sim.simulate(ref, ctx.start)
    slow = np.array([simulate_one(r, ctx.start) for r in ref])
    np.testing.assert_allclose(fast, slow, atol=1e-6, rtol=0)


def test_velocity_regulariser_is_navsims_banded_matrix_entry_by_entry():
    """Spec §2.3: R = [0 | B], B (M-2, M-1) = -1 on the diagonal of its first M-2 columns and a single +1 at
    (M-3, M-2) (NAVSIM's second band assignment overwrites the +1 band): checked entry by entry for M = 40."""
    m = sim.NUM_STEPS
    r = sim._difference_regulariser(m)
    assert r.shape == (m - 2, m)
    for i in range(m - 2):
        for j in range(m):
            want = -1.0 if j == 1 + i else (1.0 if (i, j) == (m - 3, m - 1) else 0.0)
            assert r[i, j] == want, (i, j)
    # the penalty it applies: a ridge on a_0..a_{M-4} plus (a_{M-2} - a_{M-3})^2, not the textbook jerk
    x = np.random.default_rng(3).normal(size=m)
    a = x[1:]
    ridge = np.sum(a[: m - 3] ** 2) + (a[m - 2] - a[m - 3]) ** 2
    assert np.isclose(np.sum((r @ x) ** 2), ridge)
    assert not np.isclose(np.sum((r @ x) ** 2), np.sum(np.diff(a) ** 2))


def test_velocity_fit_follows_a_speed_step():
    """A step in the reference speed: with the ridge form the fitted profile reaches both speeds away from
    the step (the 1e-4 ridge barely constrains the accelerations)."""
    speeds = np.r_[np.full(20, 5.0), np.full(20, 8.0)]
    s = np.r_[0.0, np.cumsum(speeds * sim.DT)]
    ref = np.stack([s, np.zeros(41), np.zeros(41)], axis=1)[None]
    velocity, _ = sim.fit_profiles(ref)
    assert abs(velocity[0, 5] - 5.0) < 0.05 and abs(velocity[0, 35] - 8.0) < 0.05
    assert 5.0 < velocity[0, 19] < 8.0


def test_map_index_matches_shapely_on_many_points():
    rng = np.random.default_rng(1)
    polys, shp = [], []
    for _ in range(40):
        c, n = rng.uniform(-60, 60, 2), int(rng.integers(3, 25))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        ring = c + rng.uniform(2, 12, n)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
        hole = c + 0.5 * np.stack([np.cos(ang[:3]), np.sin(ang[:3])], 1)
        polys.append([ring, hole])
        shp.append(shapely.Polygon(ring, [hole]))
    index = PolygonIndex.build(polys, cell=0.5)
    pts = np.concatenate([rng.uniform(-250, 250, (3000, 2)), rng.uniform(-70, 70, (20000, 2)),
                          np.concatenate([p[0] for p in polys])])  # vertices: boundary points
    got = np.zeros((len(pts), len(polys)), bool)
    pt, pl = index.contains_pairs(pts)
    got[pt, pl] = True
    want = np.stack([shapely.contains_xy(s, pts[:, 0], pts[:, 1]) for s in shp], 1)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(index.contains_any(pts), want.any(axis=1))


def test_map_index_window_changes_nothing_but_speed():
    """An index whose grid covers only a window answers every query like the full-grid index (points inside,
    across and outside the window, corners of boxes straddling its edge): outside the window the exact fallback."""
    rng = np.random.default_rng(4)
    polys = []
    for _ in range(30):
        c, n = rng.uniform(-60, 60, 2), int(rng.integers(3, 25))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        polys.append([c + rng.uniform(2, 15, n)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)])
    full = PolygonIndex.build(polys, cell=1.0)
    small = PolygonIndex.build(polys, cell=1.0, window=np.array([-10.0, -25.0, 30.0, 25.0]))
    assert small.nx * small.ny < full.nx * full.ny / 4
    pts = np.concatenate([rng.uniform(-80, 80, (20000, 2)), np.concatenate([p[0] for p in polys])])
    for a, b in zip(full.contains_pairs(pts), small.contains_pairs(pts)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(full.contains_any(pts), small.contains_any(pts))
    subset = rng.random(len(polys)) < 0.5
    np.testing.assert_array_equal(full.contains_any(pts, subset), small.contains_any(pts, subset))
    corners = pts[:4000, None, :] + rng.uniform(-3, 3, (4000, 4, 2))
    for a, b in zip(full.corner_membership(corners), small.corner_membership(corners)):
        np.testing.assert_array_equal(a, b)


def test_scene_grid_window_keeps_metrics():
    """On real scenes, the raw metrics of candidates within and far beyond the scene's grid window
    (``context.grid_window``) are those of the same context with full-window map indices."""
    import dataclasses

    from fte_pipeline.scene.datatypes import DRIVABLE_LAYERS, MapLayer
    from fte_pipeline.scoring import context, fused

    scenes = sample_av2_windows(3, 3, 2)
    if not scenes:
        pytest.skip("data/sample/av2 not present")
    rng = np.random.default_rng(6)
    config = ScorerConfig()
    outside = 0
    for scene in scenes:
        ctx = context.build_context(scene, config)
        m = scene.map
        drivable = [i for i in m.areas_of(*DRIVABLE_LAYERS) if len(m.area_polygons[int(i)]) >= 3]
        lanes = [[np.asarray(m.lane_polygons[i], dtype=np.float64)] for i in range(m.num_lanes)
                 if len(m.lane_polygons[i]) >= 3]
        wide = dataclasses.replace(
            ctx, drivable=PolygonIndex.from_rings(*context._area_rings(scene, np.array(drivable)),
                                                  cell=config.map_cell_size),
            lanes=PolygonIndex.build(lanes, cell=config.map_cell_size),
            intersections=PolygonIndex.from_rings(*context._area_rings(scene, m.areas_of(MapLayer.INTERSECTION)),
                                                  cell=config.map_cell_size))
        cands = _random_candidates(scene, 40, rng)
        cands[20:, :, :2] *= rng.uniform(2.0, 6.0, (20, 1, 1))  # far beyond the window
        window = context.grid_window(scene, ctx.start)
        outside += int(((cands[..., 0] > window[2]) | (np.abs(cands[..., 1]) > window[3])).any(axis=1).sum())
        np.testing.assert_array_equal(fused.raw_of_poses(ctx, cands, config)[1], fused.raw_of_poses(wide, cands, config)[1])
    assert outside > 0


@pytest.mark.parametrize("which", ["busy", "real"])
def test_metrics_match_reference(which):
    rng = np.random.default_rng(2)
    config = ScorerConfig()
    scenes = [_busy_scene()] if which == "busy" else sample_av2_windows(3, 3, 2)
    if not scenes:
        pytest.skip("data/sample/av2 not present")
    per_scene = 100 if which == "busy" else 50
    for scene in scenes:
        ctx = scene_context(scene, config)
        states = sim.simulate_poses(_random_candidates(scene, per_scene, rng), ctx.start)
        fast = raw_metrics(ctx, states, config)
        slow = [reference_raw_metrics(scene, ctx, s, config) for s in states]
        for name in BINARY:
            np.testing.assert_array_equal(fast[name], [r[name] for r in slow], err_msg=f"{scene.token} {name}")
        np.testing.assert_allclose(fast["progress"], [r["progress"] for r in slow], atol=1e-6, rtol=0)
    if which == "busy":  # the random set must exercise the interesting branches
        assert {0.0, 0.5, 1.0} <= set(fast["nc"]) and 0.0 in fast["ttc"]
        for name in ("dac", "ddc", "tlc", "lk", "c", "hc"):
            assert {0.0, 1.0} <= set(fast[name]), name
