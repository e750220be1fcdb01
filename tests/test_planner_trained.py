"""Properties of a trained planner: diversity grows with the noise scale, the command steers the samples.

A tiny model is trained once per module on hand-built intersection scenes where the logged future
follows the lane of the command (the map is the same for every command).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from planner_fixtures import make_scenes

from fte_pipeline.planner.features import FeatureConfig, scene_features, stack_features
from fte_pipeline.planner.interface import DiffusionPlanner, sample_seeds
from fte_pipeline.planner.model import ModelConfig, TrajectoryDenoiser
from fte_pipeline.planner.normalization import TrajectoryNormalizer
from fte_pipeline.planner.train import TrainSettings, train_denoiser
from fte_pipeline.rl.diagnostics import behavioral_diagnostics


@pytest.fixture(scope="module")
def planner():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # much faster than 2 contended threads on the shared test machine
    cfg = FeatureConfig(num_agents=4, num_lanes=12)
    feats = stack_features([scene_features(s, cfg, mirror=m) for s in make_scenes(60) for m in (False, True)])
    torch.manual_seed(0)
    model = TrajectoryDenoiser(ModelConfig(d_model=48, num_heads=2, num_layers=2), cfg)
    history = train_denoiser(model, TrajectoryNormalizer(), feats, None, TrainSettings(epochs=40, batch_size=32, lr=2e-3, warmup_steps=20, max_minutes=1.5))
    assert history["train_loss"][-1] < 0.3 * history["train_loss"][0]
    yield DiffusionPlanner(model, TrajectoryNormalizer())
    torch.set_num_threads(threads)


def _sample(planner, scenes, intent, scale, k=16):
    seeds = np.stack([sample_seeds(0, s.token, intent, scale, k) for s in scenes])
    return planner.sample(scenes, [intent] * len(scenes), k, scale, seeds)


def test_diversity_grows_monotonically_with_noise_scale(planner):
    scenes = make_scenes(6, start=500)
    gt = np.stack([s.ego.future_poses for s in scenes])
    pfde = [behavioral_diagnostics(_sample(planner, scenes, "straight", s), gt)["mean_pfde"] for s in (0.0, 0.5, 1.0, 1.5, 2.0)]
    assert pfde[0] == 0.0
    assert all(b > a for a, b in zip(pfde, pfde[1:])), pfde


def test_switching_the_command_changes_the_direction(planner):
    scenes = make_scenes(6, start=500)
    final = {intent: _sample(planner, scenes, intent, 1.0)[:, :, -1] for intent in ("left", "straight", "right")}
    left_y, straight_y, right_y = (np.median(final[i][..., 1], axis=1) for i in ("left", "straight", "right"))
    assert (left_y > straight_y + 2.0).all() and (right_y < straight_y - 2.0).all(), (left_y, straight_y, right_y)
    assert (np.median(final["left"][..., 2], axis=1) > 0.3).all() and (np.median(final["right"][..., 2], axis=1) < -0.3).all()
    assert (np.abs(straight_y) < 2.0).all()
