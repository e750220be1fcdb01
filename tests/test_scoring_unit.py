"""First-principles sub-score checks on hand-built straight-road scenes (tests/scoring_fixtures.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import savgol_filter

from fte_pipeline.scene.datatypes import EGO_FUTURE_TIMES
from fte_pipeline.scoring.api import ScorerConfig, ScoringInputError, scene_context, score_human, score_trajectories, simulate_candidates
from fte_pipeline.scoring.ego_geometry import ego_coords
from fte_pipeline.scoring.metrics import area, comfort
from scoring_fixtures import agent_track, make_scene, straight

NO_FILTER = ScorerConfig(human_penalty_filter=False)


def _one(scene, traj, config=NO_FILTER, reference=None):
    return score_trajectories(scene, traj[None], reference, config).iloc[0]


def test_head_on_collision_is_at_fault():
    scene = make_scene("1000000000000001", agents=[dict(type="vehicle", **agent_track(35.0, 0.0, -10.0, heading=np.pi))])
    row = _one(scene, straight(10.0))
    assert row.nc == 0.0 and row.nc_v1 == 0.0 and row.ttc == 0.0
    assert row.pdms == 0.0 and row.epdms == 0.0


def test_rear_end_by_other_is_not_at_fault():
    scene = make_scene("1000000000000002", agents=[dict(type="vehicle", **agent_track(-7.0, 0.0, 15.0))])
    row = _one(scene, straight(10.0))
    assert row.nc == 1.0 and row.nc_v1 == 1.0
    # NAVSIM's TTC compares the projected ego box at t with the object at t + f: the faster car, which
    # will be ahead of the projected box, is a violation at t = 0 (f = 0.9 s), before it ever touches us.
    assert row.ttc == 0.0


def test_grazing_static_cone_scores_half():
    cone = dict(type="traffic_cone", size=(0.5, 0.5, 0.8), **agent_track(20.0, 1.3, 0.0))
    row = _one(make_scene("1000000000000003", agents=[cone]), straight(10.0))
    assert row.nc == 0.5 and row.nc_v1 == 0.5
    assert row.pdms == pytest.approx(0.5 * (5 * row.ep_v1 + 5 * row.ttc_v1 + 2 * row.c) / 12)


def test_one_corner_off_road_fails_dac():
    scene = make_scene("1000000000000004")
    traj = straight(10.0, lateral=-0.75)
    row = _one(scene, traj)
    coords = ego_coords(simulate_candidates(scene, traj[None]))
    assert coords[0, -1, :4, 1].min() < -1.75 < coords[0, -1, :4, 1].max()  # a corner beyond the road edge
    assert row.dac == 0.0 and row.pdms == 0.0 and row.epdms == 0.0
    assert _one(scene, straight(10.0, lateral=-0.3)).dac == 1.0


def test_hard_brake_breaks_comfort():
    scene = make_scene("1000000000000005")
    x = np.minimum(10.0 * EGO_FUTURE_TIMES - 5.0 * EGO_FUTURE_TIMES**2, 5.0)  # -10 m/s^2 to a stop
    traj = np.stack([x, np.zeros(8), np.zeros(8)], 1)
    row = _one(scene, traj)
    assert row.c == 0.0 and row.hc == 0.0
    assert _one(scene, straight(10.0)).c == 1.0


def test_stop_short_gets_fractional_progress():
    scene = make_scene("1000000000000006", speed=5.0)
    ref, cand = straight(5.0), straight(5.0) * np.array([0.5, 1.0, 1.0])
    row = _one(scene, cand, reference=ref)
    ctx = scene_context(scene, NO_FILTER)
    prog = area.raw_progress(ctx, ego_coords(simulate_candidates(scene, np.stack([cand, ref]))))
    assert 0.4 < row.ep < 0.7
    assert row.ep == pytest.approx(prog[0] / prog[1], abs=1e-12)
    assert row.ep_v1 == pytest.approx(prog[0] / prog[1], abs=1e-12)
    assert row.ep_reference == "given"


def test_lingering_between_lanes_fails_lane_keeping():
    scene = make_scene("1000000000000007")
    traj = straight(10.0, lateral=1.75)
    row = _one(scene, traj)
    states = simulate_candidates(scene, traj[None])
    ctx, coords = scene_context(scene, NO_FILTER), ego_coords(states)
    multiple = area.multiple_lanes(ctx, coords, area.ego_areas(ctx, coords, states))
    assert row.lk == 0.0 and multiple[0, -10:].all()
    assert _one(scene, straight(10.0)).lk == 1.0


def test_ttc_violation_without_collision():
    lead = dict(type="vehicle", **agent_track(21.7 + 2.25, 0.0, 0.0))  # stopped car, rear at x = 21.7
    t = EGO_FUTURE_TIMES
    x = np.where(t < 3.0, 10.0 * t - 10.0 / 6.0 * t**2, 15.0)  # the tracked rollout stops 0.17 m behind it
    row = _one(make_scene("1000000000000008", agents=[lead]), np.stack([x, np.zeros(8), np.zeros(8)], 1))
    assert row.nc == 1.0 and row.ttc == 0.0 and row.ttc_v1 == 0.0


def test_oncoming_lane_fails_ddc():
    row = _one(make_scene("1000000000000009"), straight(10.0, lateral=5.8))
    assert row.ddc == 0.0 and row.ddc_v1 == 0.0 and row.epdms == 0.0
    assert row.dac == 1.0


def test_red_light_and_human_filter():
    scene = make_scene("100000000000000a", red_light_lane=True)
    assert _one(scene, straight(10.0)).tlc == 0.0
    assert _one(scene, straight(1.0)).tlc == 1.0
    human = score_human(scene, NO_FILTER).iloc[0]
    assert human.tlc == 0.0  # the logged human also runs the light ...
    assert _one(scene, straight(10.0), ScorerConfig()).tlc == 1.0  # ... so the filter forgives it


def test_dac_v1_is_unfiltered_when_the_human_leaves_the_road():
    off = straight(10.0, lateral=-0.75)  # one corner beyond the road edge
    scene = make_scene("1000000000000014", future=off)
    assert score_human(scene, NO_FILTER).iloc[0].dac == 0.0
    df = score_trajectories(scene, np.stack([off, straight(10.0)]), None, ScorerConfig())
    assert df.dac.tolist() == [1.0, 1.0]  # HEAD: the human filter forgives everyone's DAC ...
    assert df.dac_v1.tolist() == [0.0, 1.0]  # ... v1.1 does not, and PDMS is built from dac_v1
    assert df.pdms[0] == 0.0 and df.pdms[1] > 0.5 and df.epdms[0] > 0.0
    assert (df.c_v1 == df.c).all()


def test_extended_comfort_two_frames():
    scene = make_scene("100000000000000b")
    cands = np.stack([straight(10.0), straight(10.0)])
    cur = simulate_candidates(scene, cands)
    prev = cur.copy()
    prev[:, 5:] = cur[:, :-5]  # the previous frame's rollout, 0.5 s earlier, agrees exactly
    prev[1, :, 2] += np.linspace(0, 1.0, 41) ** 2  # a previous plan that yawed a lot
    df = score_trajectories(scene, cands, None, NO_FILTER, previous_states=prev, previous_dt=0.5)
    assert df.ec.tolist() == [1.0, 0.0]
    assert df.epdms[0] == pytest.approx(df.nc[0] * df.dac[0] * df.ddc[0] * df.tlc[0] * (5 * df.ep[0] + 5 * df.ttc[0] + 2 * df.lk[0] + 2 * df.hc[0] + 2) / 16)
    assert score_trajectories(scene, cands).ec.isna().all()


def test_bad_input_rows_and_shapes():
    scene = make_scene("100000000000000c")
    cands = np.stack([straight(10.0), straight(10.0), straight(10.0)])
    cands[1, 3, 0] = np.nan
    cands[2, 5, 1] = 1e7
    df = score_trajectories(scene, cands)
    assert df.valid.tolist() == [True, False, False]
    assert "NaN" in df.error[1] and "beyond" in df.error[2]
    assert (df.loc[1:, ["pdms", "epdms", "nc"]] == 0).all().all()
    assert df.pdms[0] > 0.9
    with pytest.raises(ValueError, match=r"\(2, 8\)"):
        score_trajectories(scene, np.zeros((2, 8)))
    with pytest.raises(ScoringInputError, match="100000000000000d.*drivable"):
        score_trajectories(make_scene("100000000000000d", drivable=False), cands[:1])
    with pytest.raises(ScoringInputError, match="centerline"):
        score_trajectories(make_scene("100000000000000e", route=False), cands[:1])


def test_savgol_operator_matches_scipy():
    x = np.random.default_rng(0).normal(size=(3, 41))
    for window, poly, deriv in ((41, 2, 0), (8, 2, 0), (41, 2, 1), (5, 3, 2), (15, 2, 1)):
        want = savgol_filter(x, window, poly, deriv=deriv, delta=0.1, axis=-1)
        np.testing.assert_allclose(comfort._sg(x, window, poly, deriv), want, atol=1e-10)


def test_human_scores_perfect_on_empty_road_and_pdm_closed_reference():
    scene = make_scene("100000000000000f")
    human = score_human(scene).iloc[0]
    assert human.ep_reference == "pdm_closed"
    assert (human[["nc", "dac", "ddc", "tlc", "ttc", "c", "hc", "lk"]] == 1.0).all()
    assert 0.5 < human.ep < 1.0  # PDM-Closed accelerates towards 15 m/s, the 10 m/s human does not
    slow = _one(scene, straight(3.0), ScorerConfig())
    assert 0.0 < slow.ep < 0.6  # PDM-Closed keeps ~10-15 m/s, so crawling earns little progress


def test_observation_keyframe_rules():
    from fte_pipeline.scoring.observation import build_observation

    valid_once = np.zeros(66, bool)
    valid_once[15 + 30] = True  # seen in exactly one 2 Hz frame (t = 3.0 s)
    valid_late = np.zeros(66, bool)
    valid_late[15 + 20 : 15 + 31] = True  # seen at 2.0 .. 3.0 s
    valid_off_key = np.zeros(66, bool)
    valid_off_key[15 + 21 : 15 + 24] = True  # only between keyframes: invisible to NAVSIM's 2 Hz observation
    scene = make_scene("1000000000000010", agents=[
        dict(type="vehicle", **agent_track(30.0, 3.5, 5.0, valid=valid_once)),
        dict(type="vehicle", **agent_track(30.0, 7.0, 5.0, valid=valid_late)),
        dict(type="vehicle", **agent_track(30.0, -5.0, 5.0, valid=valid_off_key)),
    ])
    obs = build_observation(scene, 51, log_replay=False)
    assert list(obs.ids) == ["a0", "a1"]
    assert obs.present[0].all() and np.allclose(obs.centroids[0, :, 0], 30.0 + 5.0 * 3.0)  # frozen box
    assert obs.present[1].tolist() == [20 <= s <= 30 for s in range(51)]
    np.testing.assert_allclose(obs.centroids[1, 20:31, 0], 30.0 + 5.0 * np.arange(20, 31) * 0.1)


def test_history_states_equal_numpy():
    """``context.history_states`` (compiled) equals the numpy interp / unwrap expressions it replaced, bit for bit:
    heading jumps of +-pi and more, repeated knots' values, NaN / inf entries."""
    from types import SimpleNamespace

    from fte_pipeline.geometry.se2 import wrap_angle
    from fte_pipeline.scene.datatypes import EGO_HISTORY_TIMES
    from fte_pipeline.scoring.context import history_states

    rng = np.random.default_rng(3)
    for case in range(400):
        poses = rng.normal(size=(4, 3)) * [10.0, 3.0, 4.0]
        poses[-1] = 0.0
        vel, acc = rng.normal(size=(4, 2)) * 5.0, rng.normal(size=(4, 2))
        if case % 4 == 1:
            poses[1, 2] = poses[0, 2] + np.pi * rng.choice([-1.0, 1.0])
            vel[2] = vel[1]
        if case % 4 == 2:
            [poses, vel, acc][case % 3][rng.integers(4), rng.integers(2)] = rng.choice([np.nan, np.inf, -np.inf])
        dt = (0.1, 0.05, 0.25)[case % 3]
        t_us = np.round(EGO_HISTORY_TIMES * 1e6).astype(np.int64)
        times = np.arange(t_us[0], t_us[-1], int(round(dt * 1e6)))[:-1] / 1e6
        want = np.zeros((len(times), 11))
        for col, values in ((0, poses[:, 0]), (1, poses[:, 1]), (3, vel[:, 0]), (4, vel[:, 1]), (5, acc[:, 0]),
                            (6, acc[:, 1])):
            want[:, col] = np.interp(times, EGO_HISTORY_TIMES, values)
        want[:, 2] = wrap_angle(np.interp(times, EGO_HISTORY_TIMES, np.unwrap(poses[:, 2])))
        ego = SimpleNamespace(history_poses=poses, history_velocities=vel, history_accelerations=acc)
        got = history_states(SimpleNamespace(ego=ego), dt)
        assert got.tobytes() == want.tobytes(), case


def test_log_replay_drops_t0_overlaps_only_for_head():
    parked = dict(type="vehicle", **agent_track(1.5, 0.5, 0.0))  # overlaps the ego box at t0
    row = _one(make_scene("1000000000000011", agents=[parked]), straight(10.0))
    assert row.nc_v1 == 0.0 and row.pdms == 0.0  # v1.1 keeps it: a stopped track hit by the ego is at fault
    assert row.nc == 1.0  # HEAD's LogReplay policy removed it


def test_ddc_intersection_exclusion_is_head_only():
    square = np.array([[-10.0, -1.75], [60.0, -1.75], [60.0, 8.75], [-10.0, 8.75]])
    row = _one(make_scene("1000000000000012", intersection=square), straight(10.0, lateral=5.8))
    assert row.ddc_v1 == 0.0 and row.ddc == 1.0


def test_pdm_closed_stops_for_a_red_light():
    from fte_pipeline.scoring.pdm_closed import pdm_closed_path

    scene = make_scene("1000000000000013", red_light_lane=True)
    ctx = scene_context(scene, NO_FILTER)
    front = ego_coords(pdm_closed_path(ctx, NO_FILTER))[:, [0, 3], 0]
    assert front.max() < 30.0 < front.max() + 15.0  # stops short of the red connector at x = 30, not far away
    t = EGO_FUTURE_TIMES
    stop_short = np.stack([np.minimum(10.0 * t - 1.25 * t**2, 19.5), np.zeros(8), np.zeros(8)], 1)
    row = _one(scene, stop_short)
    assert row.tlc == 1.0 and 0.7 < row.ep <= 1.0  # normalised by the compliant reference, not by itself


def test_warmup_scene_reaches_the_kernels_it_names():
    from fte_pipeline.scoring.warmup import warmup, warmup_scene

    scene = warmup_scene()
    ctx = scene_context(scene)
    assert len(ctx.forecast.ids) == 2 and ctx.red_lights.active.any()  # car + cone forecast, red route lane
    df = score_trajectories(scene, np.stack([scene.ego.future_poses, scene.ego.future_poses * [1.5, 1.0, 1.0]]))
    assert df.valid.all() and df.tlc[1] == 0.0  # the faster candidate enters the red lane by 4 s
    assert warmup() < 60.0


def _compiled_signatures() -> dict[str, int]:
    """How many specialisations each numba kernel of the scoring package holds in this process."""
    import sys

    from numba.core.registry import CPUDispatcher

    return {f"{name}.{attr}": len(obj.signatures) for name, module in list(sys.modules.items())
            if name.startswith("fte_pipeline.scoring") for attr, obj in vars(module).items()
            if isinstance(obj, CPUDispatcher)}


def test_warmup_leaves_nothing_to_compile_for_real_scenes(tmp_path):
    """After the install-time warm-up, scoring a real AV2 scene the ways the score stage, the search sampler and the
    reward server do (candidates alone, a given reference, a previous frame, by token from the persistent scene
    cache) adds no kernel specialisation: the first score after a fresh install compiles nothing."""
    from scoring_fixtures import sample_av2_windows

    from fte_pipeline.scoring import scene_cache
    from fte_pipeline.scoring.api import forget_scenes, scene_entry, score_columns
    from fte_pipeline.scoring.warmup import warmup

    scenes = sample_av2_windows(1, 1)
    if not scenes:
        pytest.skip("bundled AV2 sample absent")
    scene = scenes[0]
    warmup()
    before = _compiled_signatures()
    assert before["fte_pipeline.scoring.fused._score_kernel"] >= 1
    cands = np.stack([scene.ego.future_poses * [f, 1.0, 1.0] for f in (0.8, 1.0, 1.2)])
    config = ScorerConfig()
    assert score_columns(scene, cands, config=config)["valid"].all()
    score_columns(scene, cands, reference=scene.ego.future_poses, config=config)
    score_columns(scene, cands, config=config, previous_states=simulate_candidates(scene, cands))
    scene_cache.save(tmp_path, *scene_entry(scene, config), config)
    forget_scenes([scene.token])
    assert score_columns(scene.token, cands, config=config, cache_dir=tmp_path)["valid"].all()
    after = _compiled_signatures()
    assert {k: v for k, v in after.items() if v != before.get(k, 0)} == {}


def test_wrap_equals_python_modulo_bit_for_bit():
    """``simulation._wrap``'s in-range shortcut returns the bits of ``(a + pi) % (2 pi) - pi`` (Python float
    modulo) for in-range, out-of-range, boundary, signed-zero and non-finite angles."""
    from fte_pipeline.scoring.simulation import _wrap

    rng = np.random.default_rng(3)
    edges = [np.pi, -np.pi, np.nextafter(np.pi, 0), np.nextafter(-np.pi, 0), np.nextafter(np.pi, 4), 0.0, -0.0,
             2 * np.pi, -2 * np.pi, 3 * np.pi, -3 * np.pi, 1e300, -1e300, np.inf, -np.inf, np.nan]
    values = np.concatenate([rng.normal(0, 0.7, 4000), rng.uniform(-30, 30, 4000), edges])
    for a in values.tolist():
        want = (a + np.pi) % (2.0 * np.pi) - np.pi
        got = _wrap(a)
        assert np.float64(got).tobytes() == np.float64(want).tobytes(), a


def test_hypot_equals_math_hypot_bit_for_bit():
    """``simulation._hypot``'s zero-y shortcut (|x|) returns the bits of compiled ``math.hypot`` (the libm call it
    replaced; CPython's own ``math.hypot`` can differ from it by an ulp), signed zeros, subnormals, infinities and
    NaN included."""
    import math

    import numba

    from fte_pipeline.scoring.simulation import _hypot

    libm_hypot = numba.njit(lambda x, y: math.hypot(x, y))
    rng = np.random.default_rng(4)
    xs = np.concatenate([rng.normal(0, 5, 3000), [0.0, -0.0, 5e-324, -1e308, np.inf, -np.inf, np.nan]]).tolist()
    for x in xs:
        for y in (0.0, -0.0, 1.5, -3e-9, np.nan):
            assert np.float64(_hypot(x, y)).tobytes() == np.float64(libm_hypot(x, y)).tobytes(), (x, y)
