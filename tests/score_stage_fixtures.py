"""Scenes and expand shards for the score-stage / server tests, built on ``scoring_fixtures.make_scene``.

``road_scene``: the straight 3-lane road with the ego in lane 0 and a parked car in lane 1 (y = 3.5) 20 m
ahead. ``unscoreable_scene``: the same road without drivable area and route.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from fte_pipeline.scene.codec import poses_to_arrow
from fte_pipeline.scene.datatypes import Scene
from scoring_fixtures import LANE_WIDTH, agent_track, make_scene


def road_scene(token: str, speed: float = 6.0) -> Scene:
    parked = dict(type="vehicle", size=(4.5, 1.9, 1.6), **agent_track(20.0, LANE_WIDTH, 0.0))
    return make_scene(token, speed=speed, agents=[parked])


def unscoreable_scene(token: str) -> Scene:
    return make_scene(token, drivable=False, route=False)


def candidates_table(rows: list[tuple[str, str, str, float, int, np.ndarray]]) -> pa.Table:
    """An expand shard (docs/architecture.md) from (token, intent, kind, noise_scale, sample_index, poses) rows."""
    return pa.table(
        {
            "token": pa.array([r[0] for r in rows], pa.string()),
            "candidate_id": pa.array([f"{r[0]}:{r[1]}:{r[3]:g}:{r[4]}" for r in rows], pa.string()),
            "intent": pa.array([r[1] for r in rows], pa.string()),
            "kind": pa.array([r[2] for r in rows], pa.string()),
            "noise_scale": pa.array([r[3] for r in rows], pa.float64()),
            "sample_index": pa.array([r[4] for r in rows], pa.int32()),
            "seed": pa.array([1000 + i for i in range(len(rows))], pa.int64()),
            "poses": poses_to_arrow(np.stack([r[5] for r in rows]) if rows else np.zeros((0, 8, 3))),
        }
    )
