"""Routes per intent, anchors, truncated diffusion and the search sampler on real sample scenes (data/sample)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fte_pipeline.geometry.intent import LATERAL_M, TURN_RAD, agrees, geometric_intent
from fte_pipeline.planner.anchors import BRAKE_MAX, _leads, build_anchors, pdm_closed_anchors
from fte_pipeline.planner.schedule import DDIMSampler, cosine_alphas_cumprod, ddim_timesteps
from fte_pipeline.planner.search import _resample, _round0_anchor_index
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


def test_resampling_prefers_the_fit_and_round0_spreads_over_anchors():
    fitness = np.array([0.1, 0.99, 0.5, 0.98])
    idx = _resample(fitness, 16, 0.05, 0.3)
    assert set(idx) <= {1, 3} and (idx == 1).sum() >= (idx == 3).sum()
    assert np.array_equal(_resample(fitness, 16, 0.05, 0.3), idx)
    assert len(set(_resample(fitness, 400, 100.0, 0.5))) == 4  # a high temperature is nearly uniform
    assert _round0_anchor_index(40, 8).tolist() == [0, 5, 10, 15, 20, 25, 30, 35]
    assert _round0_anchor_index(3, 5).tolist() == [0, 1, 2, 0, 1]
    assert _round0_anchor_index(40, 8, first=3).tolist() == [0, 1, 2, 3, 10, 17, 25, 32]  # the first 3 always, then spread
    assert _round0_anchor_index(40, 2, first=3).tolist() == [0, 1]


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
            answers = [answer_json(trajectory_to_text(p, stats)) for p in build_anchors(scene, ir.route, **OPTS).poses[::4]]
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
