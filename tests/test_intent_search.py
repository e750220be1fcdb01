"""Routes per intent, anchors, truncated diffusion and the search sampler on real sample scenes (data/sample)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fte_pipeline.geometry.intent import LATERAL_M, TURN_RAD, agrees, geometric_intent
from fte_pipeline.geometry.kinematics import lateral_acceleration
from fte_pipeline.planner.anchors import (
    BRAKE_MAX, LATERAL_FULL_AT_M, LATERAL_PEAK_ACC, _leads, arc_lengths, build_anchors, comfortable_speed_scale, pdm_closed_anchors, perturb,
    reference_travel, retime,
)
from fte_pipeline.planner.interface import draw_noise, polynomial_projection, smooth_projection
from fte_pipeline.planner.schedule import DDIMSampler, cosine_alphas_cumprod, ddim_timesteps
from fte_pipeline.planner.search import (
    AnchorSettings, Anchors, Group, GroupResult, SearchSettings, _anchor_capped, _parents, _perturbations, _round0_anchor_index, anchor_path_kind,
    build_groups, farthest_point_order, group_budget, passes, round_plan, search,
)
from fte_pipeline.scoring.api import score_trajectories
from fte_pipeline.sources.intent_route import intent_routes, reach_m, scene_with_route

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
pytestmark = pytest.mark.skipif(not SAMPLE.exists(), reason="data/sample not present")
OPTS = dict(offsets=[-0.5, 0.0, 0.5], fractions=[0.2, 0.6, 1.0], human_scales=[0.8, 1.0, 1.2])


@pytest.fixture(scope="module")
def scenes():
    from fte_pipeline.sources.registry import get_adapter
    from fte_pipeline.sources.windowing import cut_windows

    out = []
    for name, root in (("av2", SAMPLE / "av2"), ("scenarionet", SAMPLE / "nuscenes")):
        adapter = get_adapter(name)
        for item in adapter.discover(root):
            out += cut_windows(adapter.load(item))[0][::8]
    return out


def test_geometric_intent_thresholds_and_mirror():
    ends = np.array([[20, 0, 0], [20, 1.9, 0.3], [20, 2.1, 0], [15, 8, TURN_RAD], [20, -3.5, 0.05], [10, -6, -1.2], [20, 2.5, -0.4]])
    assert geometric_intent(ends).tolist() == ["straight", "straight", "left", "left", "right", "right", "right"]
    mirrored = ends * np.array([1, -1, -1])
    swap = {"left": "right", "right": "left", "straight": "straight"}
    assert geometric_intent(mirrored).tolist() == [swap[x] for x in geometric_intent(ends)]
    assert agrees(np.array(["unknown", "left", "left"], dtype=object), ends[[0, 0, 2]]).tolist() == [True, False, True]
    assert LATERAL_M == 2.0


def test_intent_routes_realise_their_intent(scenes):
    found = {"left": 0, "straight": 0, "right": 0}
    for scene in scenes:
        routes = intent_routes(scene)
        assert set(routes) == {"left", "straight", "right"}
        own = scene.ego.command_name
        if own in routes and len(scene.route.centerline) >= 2:
            assert routes[own].own and routes[own].route is scene.route  # intra scores stay the scene's
        for intent, ir in routes.items():
            if ir.route is None:
                assert intent in ir.reason and "reach" in ir.reason or "lane" in ir.reason
                continue
            found[intent] += 1
            if ir.own:
                continue
            cl = ir.route.centerline
            assert cl.shape[1] == 3 and np.linalg.norm(cl[0, :2]) < 3.5  # starts at the ego's projection
            arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(cl[:, :2], axis=0), axis=1))])
            s = min(reach_m(scene), arc[-1])
            end = [np.interp(s, arc, cl[:, 0]), np.interp(s, arc, cl[:, 1]), np.interp(s, arc, np.unwrap(cl[:, 2]))]
            assert geometric_intent(np.array(end)) == intent
            assert set(map(str, ir.route.lane_ids)) <= set(map(str, scene.map.lane_ids))
    assert all(n > 0 for n in found.values()), found  # the sample has turns, lane changes and straight roads
    again = intent_routes(scenes[0])
    assert {k: v.reason for k, v in again.items()} == {k: v.reason for k, v in intent_routes(scenes[0]).items()}


def test_intent_route_changes_the_ep_reference(scenes):
    """An intent's route is the EP reference of its samples: PDM-Closed follows the branch."""
    changed = 0
    for scene in scenes:
        for intent, ir in intent_routes(scene).items():
            if ir.route is None or ir.own:
                continue
            routed = scene_with_route(scene, ir)
            assert routed.token == f"{scene.token}~{intent}" and routed.route is ir.route
            a = build_anchors(scene, ir.route, **OPTS)
            keep = agrees(np.full(len(a.names), intent, dtype=object), a.poses[:, -1])
            if not keep.any():
                continue
            poses = a.poses[keep]
            on_branch = score_trajectories(routed, poses)["ep"].to_numpy()
            on_scene = score_trajectories(scene, poses)["ep"].to_numpy()
            changed += int(np.abs(on_branch - on_scene).max() > 1e-6)
    assert changed >= 3


def test_anchors_start_at_the_ego_and_follow_the_human_speed(scenes):
    for scene in scenes[:12]:
        a = build_anchors(scene, scene.route, **OPTS)
        assert a.poses.shape == (len(a.names), 8, 3) and len(set(a.names)) == len(a.names)
        assert np.isfinite(a.poses).all()
        v0 = float(np.hypot(*scene.ego.velocity))
        first = np.linalg.norm(a.poses[:, 0, :2], axis=1)
        target = np.array(["|v" in n for n in a.names])
        assert np.all(first[target] - 0.5 * v0 < 0.5 * 1.5 * 0.5 + 1.0)  # never faster than the acceleration limit
        assert np.all(first[target] - 0.5 * v0 > -0.5 * BRAKE_MAX * 0.5 - 1.0)  # nor harder braking
        human = a.names.index("route+0|h1")
        step = np.linalg.norm(np.diff(np.concatenate([np.zeros((1, 2)), a.poses[human, :, :2]]), axis=0), axis=1)
        gt = np.linalg.norm(np.diff(np.concatenate([np.zeros((1, 2)), scene.ego.future_poses[:, :2]]), axis=0), axis=1)
        cl = scene.route.centerline
        rear, _ = _leads(scene, cl, np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(cl[:, :2], axis=0), axis=1))]))
        assert step.sum() <= gt.sum() * 1.1 + 1.0  # a lead only slows the human profile down
        if len(rear) == 0:
            np.testing.assert_allclose(step.sum(), gt.sum(), rtol=0.1, atol=1.0)


def test_truncated_chain_returns_a_consistent_anchor():
    """With a denoiser that predicts the anchor's own noise, the truncated chain ends at the anchor."""
    ac = cosine_alphas_cumprod()
    sampler = DDIMSampler(num_steps=5)
    x0 = torch.rand(2, 3, 8, 3) * 1.6 - 0.8
    noise = torch.randn(2, 3, 5 - 2 + 1, 8, 3)

    def denoise(x, t):
        a = float(ac[t])
        return (x - a**0.5 * x0) / (1 - a) ** 0.5

    out = sampler.sample_from(denoise, x0, 2, noise, 1.0, ac)
    assert ddim_timesteps(5)[2:] == [40, 20, 0]
    torch.testing.assert_close(out, x0, atol=3e-4, rtol=0)
    with pytest.raises(ValueError):
        sampler.sample_from(denoise, x0, 5, noise, 1.0, ac)


def test_farthest_point_parents_and_round0_spread_over_anchors():
    t = np.arange(1, 9)[None, :, None] * 0.5
    ends = np.array([[10.0, 0.0], [10.2, 0.0], [20.0, 0.0], [10.0, 6.0], [10.1, 0.1]])  # speeds (m/s) and lateral ends
    poses = np.concatenate([ends[:, :1, None] * t, ends[:, 1:, None] * (t / 4.0), np.zeros_like(t).repeat(5, 0)], axis=2)
    order = farthest_point_order(poses, np.array([0.96, 0.99, 0.97, 0.96, 0.98]))
    assert order[0] == 1 and set(order[1:3]) == {2, 3} and sorted(order.tolist()) == list(range(5))  # spread first, duplicates last
    assert np.array_equal(farthest_point_order(poses, np.ones(5)), farthest_point_order(poses, np.ones(5)))
    assert farthest_point_order(poses[:0], np.zeros(0)).size == 0
    assert _round0_anchor_index(40, 8).tolist() == [0, 5, 10, 15, 20, 25, 30, 35]
    assert _round0_anchor_index(3, 5).tolist() == [0, 1, 2, 0, 1]
    assert _round0_anchor_index(40, 8, first=3).tolist() == [0, 1, 2, 3, 10, 17, 25, 32]  # the first 3 always, then spread
    assert _round0_anchor_index(40, 2, first=3).tolist() == [0, 1]


def test_scene_budget_is_never_exceeded():
    settings = SearchSettings()
    assert sum(settings.round_sizes) <= settings.scene_budget == 256
    for groups in range(1, 6):
        budget = group_budget(settings, groups)
        plan = round_plan(settings, budget)
        assert groups * sum(plan) <= settings.scene_budget and sum(plan) == budget and len(plan) == len(settings.round_sizes)
        assert all(k >= 0 for k in plan) and plan == sorted(plan, key=lambda k: k == 0)  # zeros only at the end
    assert round_plan(settings, 85) == [32, 32, 21, 0, 0, 0]
    assert _anchor_capped([32, 32, 21], 20) == [20, 44, 21] and _anchor_capped([32, 32], 40) == [32, 32]  # each anchor once
    assert _anchor_capped([8], 5) == [8]
    with pytest.raises(ValueError):
        SearchSettings(speed_range=(1.3, 1.0))
    with pytest.raises(ValueError):
        SearchSettings(round_sizes=(4, 2))


def test_parents_pass_the_comfort_bar():
    """A sample becomes a parent only under the select stage's bar, comfort included (peak lateral acceleration)."""
    from types import SimpleNamespace

    t = np.arange(1, 9) * 0.5
    arcs = []
    for radius in (10.0, 40.0):  # 9 m/s on a circle: v^2 / r = 8.1 and 2.0 m/s^2
        phi = 9.0 * t / radius
        arcs.append(np.stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi)), phi], axis=-1))
    group = SimpleNamespace(intent="unknown", human_pdms=0.9)
    result = SimpleNamespace(poses=np.stack(arcs), pdms=np.array([1.0, 1.0]))
    assert passes(group, result, SearchSettings()).tolist() == [False, True]
    assert passes(group, result, SearchSettings(max_lateral_acc=0.0)).tolist() == [True, True]
    assert passes(group, result, SearchSettings(max_lateral_acc=1.5)).tolist() == [False, False]
    with pytest.raises(ValueError, match="max_lateral_acc"):
        SearchSettings(max_lateral_acc=-1.0)


def test_smooth_noise_is_smooth_and_deterministic():
    seeds = np.arange(600, dtype=np.int64).reshape(20, 30)
    white = draw_noise(seeds, 2).numpy()
    smooth = draw_noise(seeds, 2, smooth_basis=3).numpy()
    assert np.array_equal(smooth, draw_noise(seeds, 2, smooth_basis=3).numpy())
    p = polynomial_projection(3)
    np.testing.assert_allclose(p @ p, p, atol=1e-12)  # a projection
    np.testing.assert_allclose(np.einsum("ij,bkdjc->bkdic", p, smooth), smooth, atol=1e-5)  # inside the polynomial span
    np.testing.assert_allclose(np.einsum("ij,bkdjc->bkdic", smooth_projection(3).numpy(), white), smooth, atol=1e-5)
    assert abs(float(smooth.var()) - 1.0) < 0.1 and abs(float(white.var()) - 1.0) < 0.1  # same mean per-waypoint variance
    third = lambda z: np.abs(np.diff(np.concatenate([np.zeros_like(z[..., :1, :]), z], axis=-2), n=3, axis=-2)).mean()
    assert third(smooth) < 0.1 * third(white)  # jerk-like third differences almost vanish
    assert smooth[..., 0, :].var() < 0.5 * smooth[..., -1, :].var()  # grows from zero at t0


def test_perturbation_retimes_and_shifts_along_the_path(scenes):
    poses = np.stack([s.ego.future_poses for s in scenes])
    moving = np.linalg.norm(poses[:, -1, :2], axis=1) > LATERAL_FULL_AT_M
    n = len(poses)
    same = perturb(poses, np.ones(n), np.zeros(n))
    np.testing.assert_allclose(same[..., :2], poses[..., :2], atol=1e-9)
    # a left turn on a 30 m circle at 10 m/s, retimed x 0.8: the points of the slower drive along the same circle
    theta = 10.0 * np.arange(1, 9) * 0.5 / 30.0
    circle = lambda th: np.stack([30 * np.sin(th), 30 * (1 - np.cos(th)), th], axis=-1)[None]
    slower = perturb(circle(theta), np.array([0.8]), np.zeros(1))
    np.testing.assert_allclose(slower[0, :, :2], circle(0.8 * theta)[0, :, :2], atol=0.15)
    np.testing.assert_allclose(slower[0, :-1, 2], 0.8 * theta[:-1], atol=0.05)
    shifted = perturb(poses, np.ones(n), np.full(n, 1.5))
    h = poses[:, -1, 2]
    normal = np.einsum("nc,nc->n", shifted[:, -1, :2] - poses[:, -1, :2], np.stack([-np.sin(h), np.cos(h)], axis=1))
    travelled = np.linalg.norm(np.diff(np.concatenate([np.zeros((n, 1, 2)), poses[..., :2]], axis=1), axis=1), axis=2).sum(1)
    np.testing.assert_allclose(normal, 1.5 * np.clip(travelled / LATERAL_FULL_AT_M, 0, 1), atol=0.1)  # less when short
    assert moving.any() and (~moving).any()
    np.testing.assert_allclose(shifted[:, 0, :2], poses[:, 0, :2], atol=0.15)  # ramped in from the ego
    assert np.isfinite(shifted).all() and np.isfinite(perturb(np.zeros((2, 8, 3)), np.array([1.3, 0.7]), np.array([1.0, -1.0]))).all()


def test_lateral_shift_has_bounded_lateral_acceleration():
    """A shift of A m at 4 s on a straight 10 m/s drive: zero lateral speed and acceleration at t0, the peak
    lateral acceleration LATERAL_PEAK_ACC A / 16 m/s^2 and never more, the full shift at 4 s."""
    t = np.arange(1, 9) * 0.5
    straight = np.stack([10.0 * t, np.zeros(8), np.zeros(8)], axis=-1)[None]
    shifted = perturb(straight, np.ones(1), np.array([2.0]))[0]
    y = np.concatenate([[0.0], shifted[:, 1]])
    assert abs(y[-1] - 2.0) < 1e-9 and y[1] < 0.02 * 2.0  # eases in: a smoothstep would be 0.043 A at 0.5 s
    fine = np.linspace(0, 1, 4001)
    acc = np.gradient(np.gradient(2.0 * fine**3 * (10 - 15 * fine + 6 * fine**2), fine), fine) / 16.0
    assert abs(np.abs(acc).max() - LATERAL_PEAK_ACC * 2.0 / 16.0) < 1e-3 and abs(acc[0]) < 1e-2 and abs(acc[-1]) < 1e-2
    second = np.diff(y, n=2) / 0.25  # the 2 Hz lateral acceleration stays under the bound
    assert np.abs(second).max() <= LATERAL_PEAK_ACC * 2.0 / 16.0


def test_retime_keeps_the_path_and_restores_the_speed_profile():
    """retime(a, b): a's path, b's distance travelled by every waypoint."""
    t = np.arange(1, 9) * 0.5
    circle = lambda r, s: np.stack([r * np.sin(s / r), r * (1 - np.cos(s / r)), s / r], axis=-1)[None]
    fast = circle(30.0, 10.0 * t + 0.5 * t**2)  # accelerating on a 30 m circle
    other = circle(40.0, 12.5 * t)  # constant speed, on a wider circle
    out = retime(other, fast)[0]
    np.testing.assert_allclose(np.hypot(out[:, 0], out[:, 1] - 40.0), 40.0, atol=0.13)  # on its polyline (chord sagitta 0.12 m)
    np.testing.assert_allclose(arc_lengths(out[None])[0], arc_lengths(fast)[0], rtol=5e-3)  # at the fast one's distances (chords)
    np.testing.assert_allclose(40.0 * np.arctan2(out[:, 0], 40.0 - out[:, 1]), 10.0 * t + 0.5 * t**2, atol=0.5)
    np.testing.assert_allclose(retime(fast, fast)[..., :2], fast[..., :2], atol=1e-9)
    assert np.isfinite(retime(np.zeros((1, 8, 3)), fast)).all()


class _SlowPlanner:
    """A planner whose refine step returns its anchors 10 % slower along their own paths."""

    def features(self, scenes, intents):
        return {"command": torch.zeros(len(scenes))}

    def refine_features(self, feats, anchors, start, noise_scale, seeds, smooth_basis=0):
        flat = anchors.reshape(-1, 8, 3)
        return perturb(flat, np.full(len(flat), 0.9), np.zeros(len(flat))).reshape(anchors.shape)


def test_search_restores_the_anchor_speed_after_the_planner_step(scenes):
    from fte_pipeline.scoring.config import ScorerConfig

    scene = next(s for s in scenes if np.linalg.norm(s.ego.future_poses[-1, :2]) > 30)
    a = build_anchors(scene, scene.route, **OPTS)
    moving = np.linalg.norm(a.poses[:, -1, :2] - a.poses[:, -2, :2], axis=1) > 1.0  # a stopped end has no direction to extend
    a = Anchors(a.poses[moving], [n for n, m in zip(a.names, moving) if m])
    g = Group(scene, "unknown", "intra", scene, a, human_pdms=0.9)
    kept, slowed = (search(_SlowPlanner(), [g], SearchSettings(round_sizes=(len(a.names),), noise_scales=(1.0,), start_steps=(4,),
                                                                project=False, keep_speed=keep, smooth_residual=False), 0,
                                   ScorerConfig())[0]
                    for keep in (True, False))
    travelled = arc_lengths(a.poses)[:, -1]
    np.testing.assert_allclose(arc_lengths(kept.poses)[:, -1], travelled, rtol=2e-3)  # up to the chords of curved paths
    np.testing.assert_allclose(arc_lengths(slowed.poses)[:, -1], 0.9 * travelled, rtol=1e-2)
    np.testing.assert_array_equal(kept.pdms, score_trajectories(scene, kept.poses)["pdms"].to_numpy())  # the scorer's PDMS
    ep = lambda res: score_trajectories(scene, res.poses)["ep"].to_numpy()
    assert (ep(kept) >= ep(slowed)).all() and ep(kept).mean() > ep(slowed).mean() + 0.02  # ego progress regained


def test_widening_and_perturbed_parents_keep_the_intent(scenes):
    """Round 1 of a group with no passing sample widens from the anchors; later parents are passing samples,
    spread, perturbed, and a shift never takes a straight group's parent across the intent boundary."""
    scene = next(s for s in scenes if np.linalg.norm(s.ego.future_poses[-1, :2]) > 30)
    a = build_anchors(scene, scene.route, **OPTS)
    keep = agrees(np.full(len(a.names), "straight", dtype=object), a.poses[:, -1])
    a = Anchors(a.poses[keep], [n for n, k in zip(a.names, keep) if k])
    g = Group(scene, "straight", "intra", scene, a, human_pdms=0.9)
    settings = SearchSettings(round_sizes=(8, 16, 16), noise_scales=(1, 1, 1), start_steps=(4, 4, 4))
    idx = _round0_anchor_index(len(a.names), 8)
    res = GroupResult(a.poses[idx], np.zeros(8, np.int32), np.arange(8, dtype=np.int32), [], np.zeros(8, np.int64), np.zeros(8),
                      pdms=np.zeros(8), along=np.zeros(8, dtype=bool))
    x, names, _, widened = _parents(g, res, settings, 1, 16, 0)
    assert widened and all(n.startswith("anchor:") for n in names) and x.shape == (16, 8, 3)
    assert not set(names[:4]) & {f"anchor:{a.names[j]}" for j in idx}  # the anchors round 0 skipped come first
    assert _parents(g, res, settings, 2, 16, 0)[0] is None  # nothing passed again: stop
    res.pdms = np.array([0.99, 0.2, 0.97, 0.2, 0.2, 0.96, 0.2, 0.2])
    x, names, _, widened = _parents(g, res, settings, 1, 16, 0)
    assert not widened and set(names) == {f"{scene.token}:straight:r0:{i}" for i in (0, 2, 5)}
    assert agrees(np.full(16, "straight", dtype=object), x[:, -1]).all()
    again, _, _, _ = _parents(g, res, settings, 1, 16, 0)
    assert np.array_equal(x, again) and not np.array_equal(x, _parents(g, res, settings, 1, 16, 1)[0])


def test_pdm_closed_anchors_are_the_scorers_proposals(scenes):
    """The search's PDM-Closed anchors are the 15 proposals at 0.5 ... 4 s, the EP reference among them."""
    from fte_pipeline.scoring.api import scene_context
    from fte_pipeline.scoring.config import ScorerConfig
    from fte_pipeline.scoring.pdm_closed import pdm_closed_path

    config = ScorerConfig()
    for scene in scenes[:6]:
        a, limit = pdm_closed_anchors(scene, config)
        assert a.poses.shape == (15, 8, 3) and len(set(a.names)) == 15 and a.names[0] == "pdm+0|f0.2"
        ctx = scene_context(scene, config)
        assert limit == ctx.speed_limit or (np.isnan(limit) and np.isnan(ctx.speed_limit))
        reference = pdm_closed_path(ctx, config, "v1")[5::5]
        assert np.abs(a.poses - reference[None]).reshape(15, -1).max(axis=1).min() < 1e-9


def test_inter_intent_export_prompt_carries_the_intent(scenes):
    from fte_pipeline.cot.prompt import INTENT_TEXT, scene_user_prompt
    from fte_pipeline.export.stage import _SceneFacts

    scene = scenes[0]
    facts = _SceneFacts({}, "camera", scene_user_prompt(scene), scene.ego.future_poses, scene.source, scene.license, scene)
    own = scene.ego.command_name
    assert facts.prompt_for(own) == facts.prompt
    other = next(i for i in ("left", "right", "straight") if i != own)
    prompt = facts.prompt_for(other)
    assert f"intent (string): {INTENT_TEXT[other]}\n" in prompt and f"intent (string): {INTENT_TEXT[own]}\n" not in prompt
    assert prompt.replace(INTENT_TEXT[other], INTENT_TEXT[own], 1) == facts.prompt  # only the command differs


def test_export_rescore_uses_the_inter_intent_route(scenes):
    """The export's answer re-score scores an inter-intent sample under its intent's route, like the score stage."""
    from export_fixtures import answer_json
    from fte_pipeline.export.answer_check import answer_scores
    from fte_pipeline.export.stage import ExportConfig, ExportStage, _SceneFacts
    from fte_pipeline.scene.trajectory_text import navtrain_stats, trajectory_to_text

    stats, config = navtrain_stats(), ExportConfig(rescore_metric="pdms")
    differing = 0
    for scene in scenes:
        for intent, ir in intent_routes(scene).items():
            if ir.route is None or ir.own:
                continue
            answers = [answer_json(trajectory_to_text(p, stats)) for p in build_anchors(scene, ir.route, **OPTS, blend_s=3.0).poses[::4]]
            on_route = answer_scores(scene_with_route(scene, ir), answers, stats, "pdms") > config.rescore_min
            on_scene = answer_scores(scene, answers, stats, "pdms") > config.rescore_min
            records = [{"id": scene.token, "candidate_id": f"c{j}", "kind": "inter", "conversations": [{}, {"value": a}]}
                       for j, a in enumerate(answers)]
            facts = {scene.token: _SceneFacts({}, "camera", "", scene.ego.future_poses, scene.source, scene.license, scene)}
            report = {"checked_human": 0, "checked_expansions": 0, "human_at_or_below": 0, "dropped": []}
            kept = ExportStage._rescore(records, facts, stats, config, "test", [], report, {r["candidate_id"]: intent for r in records})
            assert [r["candidate_id"] for r in kept] == [r["candidate_id"] for r, ok in zip(records, on_route) if ok]
            differing += int((on_route != on_scene).any())
        if differing >= 2:
            break
    assert differing >= 2


class _JitterPlanner:
    """A planner whose refine step adds white (per-waypoint) jitter to its anchors."""

    def features(self, scenes, intents):
        return {"command": torch.zeros(len(scenes))}

    def refine_features(self, feats, anchors, start, noise_scale, seeds, smooth_basis=0):
        return anchors + 0.3 * np.random.default_rng(int(seeds.ravel()[0])).standard_normal(anchors.shape)


def test_search_keeps_only_the_smooth_part_of_the_planner_step(scenes):
    from fte_pipeline.scoring.config import ScorerConfig

    scene = next(s for s in scenes if np.linalg.norm(s.ego.future_poses[-1, :2]) > 30)
    a = build_anchors(scene, scene.route, **OPTS)
    g = Group(scene, "unknown", "intra", scene, a, human_pdms=0.9)
    settings = dict(round_sizes=(len(a.names),), noise_scales=(1.0,), start_steps=(4,), project=False, keep_speed=False,
                    along_path=())  # no path-kept kinds: every sample takes the planner's step
    smooth, white = (search(_JitterPlanner(), [g], SearchSettings(**settings, smooth_residual=on), 0, ScorerConfig())[0] for on in (True, False))
    p = polynomial_projection(3)
    change = smooth.poses - a.poses
    np.testing.assert_allclose(np.einsum("ij,kjc->kic", p, change), change, atol=1e-9)  # a cubic in time, 0 at t0
    assert np.abs(change).max() > 0.05 and np.abs(np.einsum("ij,kjc->kic", p, white.poses - a.poses) - (white.poses - a.poses)).max() > 0.05
    # residual_scale keeps that fraction of the (smooth) planner step: half a step, or none (the anchors themselves)
    half, none = (search(_JitterPlanner(), [g], SearchSettings(**settings, residual_scale=f), 0, ScorerConfig())[0] for f in (0.5, 0.0))
    np.testing.assert_allclose(half.poses - a.poses, 0.5 * change, atol=1e-9)
    np.testing.assert_array_equal(none.poses, a.poses)
    with pytest.raises(ValueError, match="residual_scale"):
        SearchSettings(residual_scale=1.5)


def test_perturbations_shrink_with_the_round():
    settings = SearchSettings(speed_range=(1.0, 1.3), perturb_lateral=2.0, perturb_shrink=0.5)
    for r, f in ((1, 1.0), (2, 0.5), (3, 0.25)):
        speed, lateral = _perturbations(settings, 7, 400, False, r)
        assert 1.0 <= speed.min() and speed.max() <= 1.0 + 0.3 * f and speed.max() > 1.0 + 0.25 * f
        assert np.abs(lateral).max() <= 2.0 * f and np.abs(lateral).max() > 1.8 * f
    with pytest.raises(ValueError):
        SearchSettings(perturb_shrink=0.0)


def test_anchors_that_cannot_reach_the_ep_bar_are_dropped(scenes):
    """anchor_min_travel: every kept anchor travels at least that fraction of PDM-Closed's EP reference."""
    from fte_pipeline.scoring.config import ScorerConfig

    config = ScorerConfig(human_penalty_filter=True)
    picked = [s for s in scenes if np.linalg.norm(s.ego.future_poses[-1, :2]) > 20][:4]
    every, _, _ = build_groups(picked, set(), True, [], AnchorSettings(min_travel=0.0), config)
    far, _, _ = build_groups(picked, set(), True, [], AnchorSettings(min_travel=0.9), config)
    assert [g.scene.token for g in every] == [g.scene.token for g in far]
    fewer = 0
    for g, f in zip(every, far):
        ref = reference_travel(f.scored, config)
        travel = arc_lengths(f.anchors.poses)[:, -1]
        assert ref > 5.0 and (travel >= 0.9 * ref).all() and set(f.anchors.names) <= set(g.anchors.names)
        assert set(f.anchors.names) == {n for n, t in zip(g.anchors.names, arc_lengths(g.anchors.poses)[:, -1]) if t >= 0.9 * ref}
        assert f.anchors_first == sum(n.startswith("pdm") for n in f.anchors.names)
        fewer += len(f.anchors.names) < len(g.anchors.names)
    assert fewer >= 2  # the slow speed fractions go


def test_speed_scales_are_capped_by_lateral_acceleration():
    """v^2 / r on circles; a speed-up is capped where it would exceed the lateral acceleration bound."""
    t = np.arange(1, 9) * 0.5
    circle = lambda r, v: np.stack([r * np.sin(v * t / r), r * (1 - np.cos(v * t / r)), v * t / r], axis=-1)
    wide, tight = circle(100.0, 10.0), circle(30.0, 10.0)  # 1.0 and 3.3 m/s^2
    np.testing.assert_allclose(lateral_acceleration(np.stack([wide, tight])).mean(axis=1), [1.0, 10.0**2 / 30.0], rtol=0.02)
    scale = comfortable_speed_scale(np.stack([wide, wide, tight, tight]), np.array([1.3, 1.6, 1.2, 0.9]), 2.0)
    np.testing.assert_allclose(scale, [1.3, np.sqrt(2.0 / lateral_acceleration(wide[None]).max()), 1.0, 0.9])
    faster = perturb(np.stack([wide]), scale[1:2], np.zeros(1))
    assert lateral_acceleration(faster).max() <= 2.0 * 1.03  # headings re-derived from the motion: about the bound
    assert np.array_equal(comfortable_speed_scale(np.stack([tight]), np.array([1.2]), 0.0), [1.2])  # 0: no cap


def test_human_path_anchors_follow_the_logged_line(scenes):
    from fte_pipeline.planner.anchors import human_path

    checked = 0
    for scene in scenes[:16]:
        line = human_path(scene)
        gt = np.asarray(scene.ego.future_poses)
        if np.linalg.norm(np.diff(np.concatenate([np.zeros((1, 2)), gt[:, :2]]), axis=0), axis=1).sum() < 5.0:
            assert len(line) == 0  # a standing ego has no path
            continue
        # the path passes through t0 and every logged pose, its heading continuous along it
        d = np.linalg.norm(line[None, :, :2] - gt[:, None, :2], axis=2).min(axis=1)
        assert d.max() < 1e-6 and np.linalg.norm(line[0]) == 0.0
        assert np.abs(np.diff(np.unwrap(line[:-1, 2]))).max() < 0.2
        a = build_anchors(scene, scene.route, **OPTS, with_human_path=True)
        plain = build_anchors(scene, scene.route, **OPTS)
        assert len(a.names) == len(plain.names) + 6 and [n for n in a.names if n.startswith("human|")] == [
            f"human|{p}" for p in ("v0.2", "v0.6", "v1", "h0.8", "h1", "h1.2")]
        h1 = a.poses[a.names.index("human|h1")]
        cl = line
        rear, _ = _leads(scene, cl, np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(cl[:, :2], axis=0), axis=1))]))
        if len(rear) == 0:  # nothing ahead: the human's own speed on the human's own path is the human, as comfortable
            assert np.abs(h1[:, :2] - gt[:, :2]).max() < 0.3
            assert lateral_acceleration(h1[None]).max() <= lateral_acceleration(gt[None]).max() + 0.3
            checked += 1
    assert checked >= 3


def test_longer_blend_re_centres_more_gently(scenes):
    # egos off their route's centreline: the anchor fades the offset out over blend_s, so a longer blend moves
    # sideways more gently after the first step (the first step turns the ego's heading onto the path's either
    # way); every anchor still starts at the ego
    off = [s for s in scenes if len(s.route.centerline) >= 2 and abs(_lateral_offset(s)) > 0.2 and _straight(s)]
    assert off
    for scene in off[:4]:
        quick, gentle = (build_anchors(scene, scene.route, [0.0], [0.6], [1.0], blend_s=b) for b in (3.0, 6.0))
        assert np.linalg.norm(quick.poses[:, 0, :2] - gentle.poses[:, 0, :2], axis=1).max() < 0.2
        assert lateral_acceleration(gentle.poses)[:, 1:].mean() < lateral_acceleration(quick.poses)[:, 1:].mean()


def _straight(scene) -> bool:
    """The route's first 60 m turn by under 0.05 rad (so an anchor's lateral acceleration is the blend's)."""
    cl = np.asarray(scene.route.centerline)
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(cl[:, :2], axis=0), axis=1))])
    h = np.unwrap(cl[arc <= 60.0, 2])
    return arc[-1] > 60.0 and float(np.ptp(h)) < 0.05


def _lateral_offset(scene) -> float:
    cl = np.asarray(scene.route.centerline)
    normal = np.array([-np.sin(cl[0, 2]), np.cos(cl[0, 2])])
    return float(-cl[0, :2] @ normal)


def _off_path(poses: np.ndarray, path: np.ndarray) -> np.ndarray:
    """(N,) largest distance, m, of (N, 8, 3) poses' xy from the polyline ``path`` (C, >= 2) (extended straight
    past its end)."""
    pts = np.asarray(path, dtype=np.float64)[:, :2]
    pts = np.concatenate([pts, pts[-1:] + 200.0 * (pts[-1:] - pts[-2:-1]) / np.linalg.norm(pts[-1] - pts[-2])])
    a, b = pts[:-1], pts[1:]
    q = poses[:, :, None, :2]
    u = np.clip(np.einsum("nksc,sc->nks", q - a, b - a) / np.einsum("sc,sc->s", b - a, b - a), 0.0, 1.0)
    return np.linalg.norm(q - (a + u[..., None] * (b - a)), axis=-1).min(axis=2).max(axis=1)


def test_path_kept_anchors_and_their_children_keep_the_path(scenes):
    """With ``along_path`` ("human"), the planner step moves the samples of the human-path anchors, and of every
    descendant, only along their parent's path (keep_speed then restores the parent's progress), so without
    lateral perturbations they stay on the human's line while changing speed; the other anchors' samples
    still take the planner's lateral step, and with no kinds (the old behaviour) all of them do."""
    from fte_pipeline.planner.expand_stage import ExpandConfig, _search_settings
    from fte_pipeline.scoring.config import ScorerConfig

    assert anchor_path_kind("pdm+0.5|f0.8") == "pdm" and anchor_path_kind("route-0.5|v0.6") == "route"
    assert anchor_path_kind("human|h1.2") == "human" and anchor_path_kind("left-lane|v1") == "left-lane"
    assert _search_settings(ExpandConfig()).along_path == ()  # the stage default: every sample takes the planner step
    with pytest.raises(ValueError, match="along_path"):
        SearchSettings(along_path=("sideways",))
    scene = next(s for s in scenes if np.linalg.norm(s.ego.future_poses[-1, :2]) > 30)
    a = build_anchors(scene, scene.route, **OPTS, with_human_path=True)
    moving = np.linalg.norm(a.poses[:, -1, :2] - a.poses[:, -2, :2], axis=1) > 1.0
    a = Anchors(a.poses[moving], [n for n, m in zip(a.names, moving) if m])
    human = np.array([n.startswith("human|") for n in a.names])
    assert human.sum() >= 3 and (~human).sum() >= 3
    g = Group(scene, "unknown", "intra", scene, a, human_pdms=0.0)  # every sample passes: rounds 1, 2 have parents
    n = len(a.names)
    base = dict(round_sizes=(n, n, n), noise_scales=(1.0, 1.0, 1.0), start_steps=(4, 4, 4), project=False, pass_bar=-1.0,
                perturb_lateral=0.0)
    kept, bent = (search(_JitterPlanner(), [g], SearchSettings(**base, along_path=kinds), 0, ScorerConfig())[0] for kinds in (("human",), ()))
    from fte_pipeline.planner.anchors import human_path

    line = human_path(scene)  # every human-path anchor lies on it
    r0 = kept.rounds == 0
    assert np.array_equal(kept.along[r0], human) and not bent.along.any()
    along_of = {f"{scene.token}:unknown:r{r}:{i}": v for r, i, v in zip(kept.rounds, kept.indices, kept.along)}
    assert all(along_of[p] == v for p, v in zip(kept.parents[n:], kept.along[n:]))  # children inherit it
    assert kept.along[~r0].any() and not kept.along[~r0].all()
    np.testing.assert_allclose(kept.poses[r0 & kept.along], a.poses[human], atol=0.05)  # round 0: the anchor itself
    assert _off_path(kept.poses[kept.along], line).max() < 0.1  # children too (up to chords): speed changed, path kept
    assert np.ptp(arc_lengths(kept.poses[kept.along])[:, -1]) > 2.0  # they differ along the path
    assert _off_path(bent.poses[:n][human], line).max() > 0.2  # without it the planner step bends them
    others = ~kept.along & r0
    assert np.abs(kept.poses[others] - a.poses[~human]).max() > 0.1  # others still bent
    # lateral perturbations still apply to path-kept children (the bounded quintic shift)
    shifted = search(_JitterPlanner(), [g], SearchSettings(**{**base, "perturb_lateral": 1.5}, along_path=("human",)), 0, ScorerConfig())[0]
    assert _off_path(shifted.poses[shifted.along & (shifted.rounds > 0)], line).max() > 0.3
