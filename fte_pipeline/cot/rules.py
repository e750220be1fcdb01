"""The model-free CoT backend: facts, meta-behaviour and explanation of one sample from its scene.

The four stages for trajectory ``poses`` (8, 3; NAVSIM ego rear-axle frame at t0, metres/radians):
critical objects from :func:`objects.analyse` (relative to the sample's swept path), the meta-behaviour
from :func:`behaviour.meta_behaviour`, the explanation from :func:`explanation.compose` and the
normalized trajectory text; the answer is validated against the released schema.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fte_pipeline.cot.answer import build_answer
from fte_pipeline.cot.behaviour import MetaBehaviour, meta_behaviour
from fte_pipeline.cot.explanation import compose
from fte_pipeline.cot.objects import CriticalFacts, analyse
from fte_pipeline.scene.trajectory_text import TrajectoryStats
from fte_pipeline.scene.datatypes import Scene


@dataclass
class Derived:
    """What the rules know about one sample, and their answer."""

    facts: CriticalFacts
    meta: MetaBehaviour
    answer: dict[str, Any]


def derive(scene: Scene, poses: np.ndarray, intent: str, sample_id: str, stats: TrajectoryStats, seed: int = 0) -> Derived:
    """The rules answer for one sample (``sample_id`` seeds the wording)."""
    facts = analyse(scene, poses)
    meta = meta_behaviour(scene, poses, facts)
    text = compose(scene, facts, meta, intent, sample_id, seed)
    return Derived(facts, meta, build_answer(facts.flags, text, meta.speed, meta.command, poses, stats))
