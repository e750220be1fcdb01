"""All sub-metrics of K simulated rollouts before EP normalisation (both NAVSIM versions), in readable numpy.

The scorer itself runs the fused compiled pass (``scoring/fused.py``) that computes the same values operation
by operation; this module is the form it is checked against (tests/test_fused_scorer.py)."""

from __future__ import annotations

import numpy as np

from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import SceneContext
from fte_pipeline.scoring.ego_geometry import ego_coords
from fte_pipeline.scoring.metrics import area, collision, comfort


def raw_metrics(
    ctx: SceneContext,
    states: np.ndarray,
    config: ScorerConfig,
    use_history: bool = True,
    previous: tuple[np.ndarray, float] | None = None,
    with_v1: bool = True,
) -> dict[str, np.ndarray]:
    """(K,) arrays from (K, 41, 11) states: HEAD ``nc, dac, ddc, tlc, ttc, lk, hc, ec, progress`` and, if
    ``with_v1``, v1.1 ``nc_v1, ddc_v1, ttc_v1, c``. ``previous`` = (previous-frame states (K, 41, 11), dt s) for EC."""
    coords = ego_coords(states)
    areas = area.ego_areas(ctx, coords, states)
    out = {
        "nc": collision.no_at_fault_collisions(states, coords, areas, ctx.obs_v2, ctx.lanes, config),
        "dac": area.drivable_area_compliance(areas),
        "ddc": area.driving_direction_compliance(coords, areas, config, head=True),
        "tlc": collision.traffic_light_compliance(coords, ctx.red_lights),
        "ttc": collision.time_to_collision(
            states, coords, areas, ctx.obs_v2, ctx.lanes, config.ttc_last_step_v2, config
        ),
        "lk": area.lane_keeping(ctx, coords, areas, config),
        "hc": comfort.history_comfort(states, ctx.history if use_history else None),
        "ec": np.full(len(states), np.nan),
        "progress": area.raw_progress(ctx, coords),
    }
    if with_v1:
        out["nc_v1"] = collision.no_at_fault_collisions(states, coords, areas, ctx.obs_v1, ctx.lanes, config)
        out["ddc_v1"] = area.driving_direction_compliance(coords, areas, config, head=False)
        out["ttc_v1"] = collision.time_to_collision(
            states, coords, areas, ctx.obs_v1, ctx.lanes, config.ttc_last_step_v1, config
        )
        out["c"] = comfort.comfort_v1(states)
    if previous is not None:
        out["ec"] = comfort.extended_comfort(states, previous[0], previous[1], config)
    return out
