"""Re-scores what the trainer sees: the exported answer's trajectory, rounded to 2 decimals and de-normalized.

Selection scores the raw expansion poses with PDMS v1.1 (comfort C); the RL reward scores the *answer text*:
it parses ``future_trajectory`` (z-scores rounded to 2 decimals), de-normalizes it with the export's stats and
scores that with the released server metric. Rounding alone moves a reward by up to 0.17, so the export
re-scores every sample the way the reward will and keeps an expansion only if that passes too.

Metrics (``RESCORE_METRICS``): ``released_pdms`` (default; the released reward server's ``pdms``,
``NC * DAC * (5 EP + 5 TTC + 2 HC) / 12``), ``sdr`` (its ``pdms_scaled``, the GRPO training signal), ``pdms``
(v1.1, what ``select`` uses) and ``epdms`` (v2), all on [0, 1]; ``none`` switches the check off.
"""

from __future__ import annotations

import numpy as np

from fte_pipeline.scene.trajectory_text import TrajectoryStats, text_to_trajectory
from fte_pipeline.scene.datatypes import Scene
from fte_pipeline.scoring.reward import released_pdms, score_with_sdr

RESCORE_METRICS = ("released_pdms", "sdr", "pdms", "epdms", "none")


def answer_poses(answers: list[str], stats: TrajectoryStats) -> np.ndarray:
    """(K, 8, 3) the trajectories the reward parser reads from ``answers`` (metres / radians); NaN rows where an
    answer does not parse."""
    out = np.full((len(answers), 8, 3), np.nan)
    for i, text in enumerate(answers):
        poses = text_to_trajectory(text, stats)
        if poses is not None:
            out[i] = poses
    return out


def answer_scores(scene: Scene, answers: list[str], stats: TrajectoryStats, metric: str) -> np.ndarray:
    """(K,) ``metric`` of each answer's parsed, de-normalized trajectory in ``scene`` (0 for an unparseable one).

    One vectorized scorer call per scene; raises ``ScoringInputError`` for a scene that cannot be scored.
    """
    if metric not in RESCORE_METRICS or metric == "none":
        raise ValueError(f"answer_scores: metric must be one of {RESCORE_METRICS[:-1]}, got {metric!r}")
    poses = answer_poses(answers, stats)
    parsed = np.isfinite(poses).all(axis=(1, 2))
    out = np.zeros(len(answers))
    if parsed.any():
        table = score_with_sdr(scene, poses[parsed], variant="pdms")
        values = released_pdms(table) if metric == "released_pdms" else table[metric].to_numpy(np.float64)
        out[parsed] = np.nan_to_num(values, nan=0.0)
    return out
