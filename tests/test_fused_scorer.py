"""The fused per-call kernel (scoring/fused.py) against the readable numpy path it replaced
(``metrics.evaluate.raw_metrics`` + ``aggregate.columns_from_raw`` over ``simulation.simulate_poses``):
every score column bit for bit (``np.array_equal``, NaN = NaN), on real sample scenes and constructed ones
that reach the red-light, collision, history and extended-comfort branches, with invalid rows mixed in."""

from __future__ import annotations


import numpy as np
import pytest

from fte_pipeline.scoring import fused, simulation as sim
from fte_pipeline.scoring.aggregate import columns_from_raw
from fte_pipeline.scoring.api import SCORE_COLUMNS, ScorerConfig, _baselines, scene_context, score_columns
from fte_pipeline.scoring.metrics.evaluate import raw_metrics
from fte_pipeline.scoring.pdm_closed import _forecast_context, pdm_closed_proposals
from scoring_fixtures import agent_track, make_scene, sample_av2_windows


def _constructed_scenes():
    agents = [
        dict(type="vehicle", **agent_track(22.0, 0.0, 3.0)),
        dict(type="vehicle", **agent_track(12.0, 3.5, 10.0)),
        dict(type="vehicle", **agent_track(70.0, 7.0, -9.0, heading=np.pi)),
        dict(type="pedestrian", size=(0.6, 0.6, 1.7), **agent_track(28.0, -2.5, 0.0, 1.0)),
        dict(type="traffic_cone", size=(0.5, 0.5, 0.8), **agent_track(16.0, 1.5, 0.0)),
    ]
    square = np.array([[45.0, -1.75], [65.0, -1.75], [65.0, 8.75], [45.0, 8.75]])
    return [make_scene("fa00000000000001", agents=agents, intersection=square, red_light_lane=True),
            make_scene("fa00000000000002", speed=3.0, red_light_lane=True)]


def _candidates(scene, k: int, rng: np.random.Generator) -> np.ndarray:
    gt = np.asarray(scene.ego.future_poses, dtype=np.float64)
    ramp = (np.arange(1, 9) / 8)[None, :, None]
    cands = gt[None] * rng.uniform(0.5, 1.4, (k, 1, 1)) + rng.normal(0, 1, (k, 1, 3)) * [3.0, 1.5, 0.1] * ramp
    cands += rng.normal(0, 1, (k, 8, 3)) * [0.2, 0.1, 0.02]
    cands[0] = gt
    cands[1, 4, 1] = np.nan  # invalid rows keep their zeros
    cands[2, 7, 0] = 5000.0
    return cands


def _numpy_columns(scene, cands, config, previous=None):
    """The pre-fusion path: numpy simulation + raw_metrics + columns_from_raw for the valid rows."""
    ctx = scene_context(scene, config)
    base = _baselines(scene, ctx, config, need_pdm_closed=True)
    good = np.flatnonzero(np.isfinite(cands).all(axis=(1, 2)) & (np.abs(cands[..., :2]).max(axis=(1, 2)) <= 1000.0))
    states = sim.simulate_poses(cands[good], ctx.start)
    prev = None if previous is None else (previous[good], 0.5)
    raw = raw_metrics(ctx, states, config, use_history=True, previous=prev)
    human = base["human"] if config.human_penalty_filter else None
    return good, columns_from_raw(raw, base["pdm_closed"], base["pdm_closed_v1"], config, human)


@pytest.mark.parametrize("config", [ScorerConfig(), ScorerConfig(human_penalty_filter=False)], ids=["filter", "raw"])
def test_fused_columns_equal_the_numpy_path_bit_for_bit(config):
    rng = np.random.default_rng(11)
    scenes = _constructed_scenes() + sample_av2_windows(6, 3)
    checked = 0
    for scene in scenes:
        cands = _candidates(scene, 24, rng)
        for k in (24, 8, 3):  # the velocity fit's BLAS call is per call shape: compare shape by shape
            got = score_columns(scene, cands[:k], config=config)
            good, want = _numpy_columns(scene, cands[:k], config)
            assert got["valid"].tolist() == [i in set(good) for i in range(k)]
            for name in SCORE_COLUMNS:
                assert np.array_equal(got[name][good], want[name], equal_nan=True), (scene.token, k, name)
                assert (got[name][~got["valid"]] == 0.0).all() or name == "ec"
                checked += 1
    assert checked == len(scenes) * 3 * len(SCORE_COLUMNS)


def test_fused_extended_comfort_and_history_equal_the_numpy_path():
    rng = np.random.default_rng(12)
    scene = _constructed_scenes()[0]
    config = ScorerConfig()
    cands = _candidates(scene, 12, rng)
    previous = sim.simulate_poses(np.nan_to_num(cands * 0.97, nan=0.0), scene_context(scene, config).start)
    got = score_columns(scene, cands, config=config, previous_states=previous, previous_dt=0.5)
    good, want = _numpy_columns(scene, cands, config, previous)
    assert 0.0 < np.nanmean(want["ec"]) and np.isfinite(got["ec"][good]).all()
    for name in SCORE_COLUMNS:
        assert np.array_equal(got[name][good], want[name], equal_nan=True), name


def test_fused_raw_metrics_of_pdm_closed_proposals_equal_raw_metrics():
    """The cold path scores PDM-Closed's 15 proposals on the forecast (red lights held) with the fused kernel."""
    config = ScorerConfig()
    for scene in _constructed_scenes() + sample_av2_windows(3, 3):
        ctx = scene_context(scene, config)
        proposals = pdm_closed_proposals(ctx, config)
        forecast = _forecast_context(ctx)
        states, raw = fused.raw_of_references(forecast, proposals, config, use_history=False)
        want = raw_metrics(forecast, sim.simulate(proposals, ctx.start), config, use_history=False)
        np.testing.assert_array_equal(states, sim.simulate(proposals, ctx.start))
        for name, value in fused.raw_dict(raw).items():
            assert np.array_equal(value, want[name], equal_nan=True), (scene.token, name)


def test_fused_kernel_reaches_red_lights_and_collisions():
    """Guards the comparison above against vacuity: the candidates fail and pass TLC, NC, TTC and DAC, and
    their EP / PDMS take many values."""
    rng = np.random.default_rng(11)
    got = [score_columns(s, _candidates(s, 24, rng), config=ScorerConfig(human_penalty_filter=False))
           for s in _constructed_scenes() + sample_av2_windows(6, 3)]
    cols = {name: np.concatenate([g[name][g["valid"]] for g in got]) for name in SCORE_COLUMNS}
    for name in ("tlc", "nc", "ttc", "dac", "c", "hc"):
        assert (cols[name] < 1.0).any() and (cols[name] == 1.0).any(), name
    for name in ("ep", "ep_v1", "pdms", "epdms"):
        assert len(set(np.round(cols[name], 6))) > 20, name


def test_nc_chunk_prefilter_changes_no_result():
    """NC's chunk prefilter (``collision.nc_chunk_windows``) only skips objects the per-step test skips: NC with
    the real chunk windows equals NC with windows that let every near object through, per candidate, on real
    and constructed scenes whose candidates hit (NC < 1) and miss objects; and it does skip objects."""
    from fte_pipeline.scoring import ego_geometry
    from fte_pipeline.scoring.metrics.area import ego_areas
    from fte_pipeline.scoring.metrics.collision import nc_chunk_windows, nc_kernel

    config = ScorerConfig()
    rng = np.random.default_rng(5)
    hits = skipped = 0
    for scene in _constructed_scenes() + sample_av2_windows(6, 3):
        ctx = scene_context(scene, config)
        cands = _candidates(scene, 32, rng)[3:]  # the valid rows
        states = sim.simulate_poses(cands, ctx.start)
        coords = ego_geometry.ego_coords(states)
        for obs in (ctx.obs_v2, ctx.obs_v1):
            if len(obs.ids) == 0:
                continue
            windows = nc_chunk_windows(obs.centroids, obs.present, obs.radius)
            everything = np.empty_like(windows)
            everything[..., :2], everything[..., 2:] = -np.inf, np.inf
            got = []
            for chunk in (windows, everything):
                areas = ego_areas(ctx, coords, states)  # a fresh lazily filled multiple-lanes memo per run
                got.append(nc_kernel(states, coords, areas.non_drivable, areas.multi_memo, ctx.lanes.arrays(),
                                     obs.corners, obs.centroids, obs.present, obs.radius, obs.is_agent, obs.speed,
                                     obs.bounds_lo, obs.bounds_hi, chunk, config.collision_stopped_speed,
                                     config.behind_angle_deg, config.static_collision_score,
                                     ego_geometry.CIRCUMRADIUS))
            assert np.array_equal(got[0], got[1]), scene.token
            hits += int((got[0] < 1.0).sum())
            # (candidate, chunk, object) triples the prefilter rules out: window off the chunk's grown centre box
            centre = np.pad(coords[:, :, ego_geometry.CENTER], ((0, 0), (0, -coords.shape[1] % 8), (0, 0)), mode="edge")
            centre = centre.reshape(len(coords), -1, 8, 2)
            lo = centre.min(axis=2)[:, :, None] - ego_geometry.CIRCUMRADIUS
            hi = centre.max(axis=2)[:, :, None] + ego_geometry.CIRCUMRADIUS
            w = windows[None, : lo.shape[1]]
            off = (lo[..., 0] > w[..., 2]) | (hi[..., 0] < w[..., 0]) | (lo[..., 1] > w[..., 3]) | (hi[..., 1] < w[..., 1])
            skipped += int((off & np.isfinite(w[..., 0])).sum())
    assert hits > 0 and skipped > 0
