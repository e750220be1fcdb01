"""Map-based sub-metrics: ego-area flags, DAC, DDC, EP raw progress, LK. Arrays are (K, T) over 41 steps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import SceneContext
from fte_pipeline.scoring.ego_geometry import CENTER


@dataclass
class EgoAreas:
    """Per (proposal, step) flags (K, T) bool.

    The multiple-lanes flag only matters where NC / TTC judge a contact, so it is evaluated lazily by their
    kernels: ``multi_memo`` (K, T) int8 holds -1 (not evaluated yet), 0 or 1; :func:`multiple_lanes` fills it all.
    """

    multi_memo: np.ndarray
    non_drivable: np.ndarray
    oncoming: np.ndarray
    center_in_intersection: np.ndarray
    rear_in_intersection: np.ndarray


def ego_areas(ctx: SceneContext, coords: np.ndarray, states: np.ndarray) -> EgoAreas:
    """Flags from (K, T, 5, 2) ego box coords and (K, T, 11) states."""
    k, t = coords.shape[:2]
    corners = coords[:, :, :4]
    non_drivable = ~ctx.drivable.contains_any(corners.reshape(-1, 2)).reshape(k, t, 4).all(axis=2)
    center = coords[:, :, CENTER].reshape(-1, 2)
    in_route = ctx.lanes.contains_any(center, ctx.lane_on_route)
    center_int = ctx.intersections.contains_any(center)
    rear_int = ctx.intersections.contains_any(states[..., :2].reshape(-1, 2))
    return EgoAreas(
        multi_memo=np.full((k, t), -1, dtype=np.int8),
        non_drivable=non_drivable,
        oncoming=~in_route.reshape(k, t),
        center_in_intersection=center_int.reshape(k, t),
        rear_in_intersection=rear_int.reshape(k, t),
    )


def multiple_lanes(ctx: SceneContext, coords: np.ndarray, areas: EgoAreas) -> np.ndarray:
    """(K, T) bool: more than one lane polygon holds a corner and none holds all 4 (fills ``multi_memo``)."""
    k, t = coords.shape[:2]
    touched, full = ctx.lanes.corner_membership(coords[:, :, :4].reshape(k * t, 4, 2))
    areas.multi_memo[:] = ((touched > 1) & ~full).reshape(k, t)
    return areas.multi_memo == 1


def drivable_area_compliance(areas: EgoAreas) -> np.ndarray:
    """(K,) DAC in {0, 1}."""
    return (~areas.non_drivable.any(axis=1)).astype(np.float64)


def driving_direction_compliance(coords: np.ndarray, areas: EgoAreas, config: ScorerConfig, head: bool) -> np.ndarray:
    """(K,) DDC in {0, 0.5, 1}; ``head`` adds the intersection exclusion."""
    center = coords[:, :, CENTER]
    step = np.zeros(center.shape[:2])
    step[:, 1:] = np.hypot(*np.moveaxis(np.diff(center, axis=1), -1, 0))
    keep = areas.oncoming & ~areas.center_in_intersection if head else areas.oncoming
    step = np.where(keep, step, 0.0)
    csum = np.concatenate([np.zeros((len(step), 1)), np.cumsum(step, axis=1)], axis=1)
    h = config.ddc_horizon_steps
    idx = np.arange(step.shape[1])
    window = csum[:, idx + 1] - csum[:, np.maximum(idx - h, 0)]
    worst = window.max(axis=1)
    half = np.where(worst < config.ddc_violation_threshold, 0.5, 0.0)
    return np.where(worst < config.ddc_compliance_threshold, 1.0, half)


def raw_progress(ctx: SceneContext, coords: np.ndarray) -> np.ndarray:
    """(K,) max(0, along-centerline progress of the box centre from step 0 to the last step), m."""
    ends = np.stack([coords[:, 0, CENTER], coords[:, -1, CENTER]], axis=1).reshape(-1, 2)
    proj = ctx.centerline.project(ends).reshape(-1, 2)
    return np.maximum(0.0, proj[:, 1] - proj[:, 0])


def lane_keeping(ctx: SceneContext, coords: np.ndarray, areas: EgoAreas, config: ScorerConfig) -> np.ndarray:
    """(K,) LK in {0, 1}: 0 after >= 20 consecutive non-intersection steps farther than 0.5 m from the centerline."""
    k, t = coords.shape[:2]
    far = ctx.centerline.beyond(coords[:, :, CENTER].reshape(-1, 2)).reshape(k, t)
    counted = ~areas.center_in_intersection
    bad = (far & counted).astype(np.int64)
    reset = counted & ~far
    c = np.cumsum(bad, axis=1)
    last_reset = np.maximum.accumulate(np.where(reset, c, 0), axis=1)
    run = c - last_reset
    return (~(run >= config.lane_keeping_steps).any(axis=1)).astype(np.float64)
