"""Planner building blocks: schedule, sampler noise scaling, features, seeds, checkpoints, plug-in loading."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from planner_fixtures import make_scene, make_scenes

from fte_pipeline.planner.checkpoint import load_checkpoint, save_checkpoint
from fte_pipeline.planner.features import FeatureConfig, FeatureError, scene_features
from fte_pipeline.planner.interface import DiffusionPlanner, Planner, draw_noise, load_planner, sample_seed, sample_seeds
from fte_pipeline.planner.model import ModelConfig, TrajectoryDenoiser
from fte_pipeline.planner.normalization import TrajectoryNormalizer
from fte_pipeline.planner.schedule import DDIMSampler, cosine_alphas_cumprod, ddim_timesteps

TINY = ModelConfig(d_model=32, num_heads=2, num_layers=1)


def _planner(seed: int = 0, **sampler) -> DiffusionPlanner:
    torch.manual_seed(seed)
    model = TrajectoryDenoiser(TINY, FeatureConfig(num_agents=4, num_lanes=8))
    for p in model.parameters():  # untrained but non-trivial (the zero-initialised heads would output 0)
        torch.nn.init.normal_(p, std=0.2)
    return DiffusionPlanner(model, TrajectoryNormalizer(), DDIMSampler(**sampler))


def _seeds(scenes, intent, scale, k):
    return np.stack([sample_seeds(0, s.token, intent, scale, k) for s in scenes])


def test_cosine_schedule_and_leading_timesteps():
    ac = cosine_alphas_cumprod()
    assert ac.shape == (100,)
    assert ac[0].item() == pytest.approx(0.99937, abs=2e-5)
    assert ac[99].item() == pytest.approx(2.4e-7, rel=0.1)
    assert ac[80].item() == pytest.approx(0.0851, abs=5e-4)
    assert ddim_timesteps(5) == [80, 60, 40, 20, 0]
    with pytest.raises(ValueError):
        ddim_timesteps(0)


def test_noise_scale_multiplies_only_the_injected_noise():
    sampler = DDIMSampler(noise_clip=0.0)
    x, eps, z = torch.randn(2, 3, 8, 3), torch.randn(2, 3, 8, 3), torch.randn(2, 3, 8, 3)
    a, a_prev = 0.3261, 0.6325
    mean = sampler.step(x, eps, a, a_prev, z, 0.0)
    sigma = math.sqrt((1 - a_prev) / (1 - a) * (1 - a / a_prev))
    for s in (0.5, 1.0, 2.0):
        torch.testing.assert_close(sampler.step(x, eps, a, a_prev, z, s) - mean, s * sigma * z, atol=1e-5, rtol=1e-4)
    clipped = DDIMSampler(noise_clip=1.0).step(x, eps, a, a_prev, z, 2.0) - mean
    torch.testing.assert_close(clipped, 2.0 * sigma * z.clamp(-1, 1), atol=1e-5, rtol=1e-4)


def test_sample_shapes_and_range():
    planner = _planner()
    scenes = make_scenes(3)
    out = planner.sample(scenes, ["left", "straight", "unknown"], 5, 1.0, _seeds(scenes, "left", 1.0, 5))
    assert out.shape == (3, 5, 8, 3) and out.dtype == np.float64 and np.isfinite(out).all()
    box = TrajectoryNormalizer()
    assert (out[..., 0] >= box.low[0] - 1e-4).all() and (out[..., 0] <= box.high[0] + 1e-4).all()
    with pytest.raises(ValueError, match="seeds must have shape"):
        planner.sample(scenes, ["left"] * 3, 5, 1.0, np.zeros((3, 4), dtype=np.int64))
    assert isinstance(planner, Planner)


def test_noise_scale_zero_gives_identical_samples_and_positive_differs():
    planner = _planner()
    scenes = make_scenes(2)
    zero = planner.sample(scenes, ["left", "right"], 6, 0.0, _seeds(scenes, "left", 0.0, 6))
    np.testing.assert_array_equal(zero, np.broadcast_to(zero[:, :1], zero.shape))
    one = planner.sample(scenes, ["left", "right"], 6, 1.0, _seeds(scenes, "left", 1.0, 6))
    assert np.abs(one - one[:, :1]).max() > 1e-3


def test_samples_are_reproducible_and_independent_of_batch():
    planner = _planner()
    scenes = make_scenes(3)
    seeds = _seeds(scenes, "straight", 1.5, 8)
    a = planner.sample(scenes, ["straight"] * 3, 8, 1.5, seeds)
    np.testing.assert_array_equal(a, planner.sample(scenes, ["straight"] * 3, 8, 1.5, seeds))
    alone = planner.sample(scenes[1:2], ["straight"], 3, 1.5, seeds[1:2, 5:8])
    np.testing.assert_allclose(alone[0], a[1, 5:8], atol=1e-4)


def test_sample_seeds_depend_on_every_key():
    base = sample_seed(0, "abc", "left", 1.0, 3)
    others = {sample_seed(1, "abc", "left", 1.0, 3), sample_seed(0, "abd", "left", 1.0, 3), sample_seed(0, "abc", "right", 1.0, 3),
              sample_seed(0, "abc", "left", 1.5, 3), sample_seed(0, "abc", "left", 1.0, 4)}
    assert base not in others and len(others) == 5 and 0 <= base < 2**63
    assert sample_seeds(0, "abc", "left", 1.0, 5)[3] == base
    noise = draw_noise(np.array([[base, base + 1]]), 6)
    assert noise.shape == (1, 2, 6, 8, 3) and not torch.equal(noise[0, 0], noise[0, 1])


def test_features_shapes_mirror_and_command_override():
    cfg = FeatureConfig(num_agents=4, num_lanes=8, lane_points=6)
    scene = make_scene(0, command="left")
    f = scene_features(scene, cfg)
    assert f["ego"].shape == (33,) and f["agents"].shape == (4, 16) and f["lanes"].shape == (8, cfg.lane_dim)
    assert f["agent_mask"].sum() == 3 and f["lane_mask"].sum() == 8  # 3 lanes of ~60 m in 20 m pieces, capped at 8
    assert scene_features(scene, FeatureConfig(num_lanes=16))["lane_mask"].sum() == 9
    assert int(f["command"]) == 0
    m = scene_features(scene, cfg, mirror=True)
    assert int(m["command"]) == 2  # left -> right
    np.testing.assert_allclose(m["target"][:, 1], -f["target"][:, 1])
    np.testing.assert_allclose(m["agents"][:, 1], -f["agents"][:, 1])
    assert int(scene_features(scene, cfg, command="unknown")["command"]) == 3
    scene.agents.poses[0, 15, 0] = np.nan
    with pytest.raises(FeatureError, match="agents.poses"):
        scene_features(scene, cfg)


def test_checkpoint_round_trip(tmp_path):
    planner = _planner()
    norm = TrajectoryNormalizer.fit(np.stack([s.ego.future_poses for s in make_scenes(6)]))
    path = save_checkpoint(tmp_path / "p.pt", planner.model, norm, {"note": "test", "losses": [1.0, 0.5]})
    torch.load(path, weights_only=True)  # plain tensors and primitives only
    model, norm2, meta = load_checkpoint(path)
    assert norm2 == norm and meta["losses"] == [1.0, 0.5] and model.model_cfg == TINY
    for (name, p), (_, q) in zip(planner.model.state_dict().items(), model.state_dict().items()):
        assert torch.equal(p, q), name
    scenes = make_scenes(2)
    seeds = _seeds(scenes, "left", 1.0, 4)
    a = DiffusionPlanner(planner.model, norm).sample(scenes, ["left"] * 2, 4, 1.0, seeds)
    b = load_planner("", str(path)).sample(scenes, ["left"] * 2, 4, 1.0, seeds)
    np.testing.assert_array_equal(a, b)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        load_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")


def test_load_planner_module_class():
    planner = load_planner("planner_fixtures:StraightLinePlanner", "7.0")
    scenes = make_scenes(2)
    out = planner.sample(scenes, ["left", "left"], 3, 1.0, _seeds(scenes, "left", 1.0, 3))
    assert out.shape == (2, 3, 8, 3) and out[0, 0, -1, 0] == pytest.approx(28.0)
    with pytest.raises(ValueError, match="module:Class"):
        load_planner("no_colon", "")
    with pytest.raises(ValueError, match="has no class"):
        load_planner("planner_fixtures:Nope", "")


def test_bf16_precision_is_close_to_fp32():
    fp32 = _planner()
    bf16 = DiffusionPlanner(fp32.model, fp32.normalizer, DDIMSampler(), precision="bf16")
    scenes = make_scenes(2)
    seeds = _seeds(scenes, "left", 1.0, 4)
    a = fp32.sample(scenes, ["left"] * 2, 4, 1.0, seeds)
    b = bf16.sample(scenes, ["left"] * 2, 4, 1.0, seeds)
    assert b.dtype == np.float64 and np.isfinite(b).all()
    assert 0 < np.abs(a - b).max() < 2.0
    with pytest.raises(ValueError, match="precision"):
        DiffusionPlanner(fp32.model, fp32.normalizer, precision="fp16")
