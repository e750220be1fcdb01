"""Scorer configuration: NAVSIM PDMS (v1.1) / EPDMS (HEAD) constants as documented dataclass fields.

Every default equals the value used by NAVSIM / nuPlan (see docs/scoring.md and the pdm-score spec);
change them only for ablations.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields


def _f(default, help_text: str):
    return field(default=default, metadata={"help": help_text})


@dataclass(frozen=True)
class ScorerConfig:
    """Constants of the PDM scorer. Distances in metres, times in seconds, speeds m/s."""

    human_penalty_filter: bool = _f(
        True,
        "EPDMS only (NAVSIM HEAD): sub-metric columns where the logged human trajectory scores exactly 0 are set "
        "to 1 for the candidate and the products are rebuilt (post-2025-09-29 behaviour). PDMS v1.1 is unfiltered.",
    )
    # --- aggregation weights -------------------------------------------------------------------------
    weight_ep: float = _f(5.0, "weight of ego progress (PDMS and EPDMS)")
    weight_ttc: float = _f(5.0, "weight of time-to-collision (PDMS and EPDMS)")
    weight_c: float = _f(2.0, "weight of v1.1 comfort in PDMS")
    weight_lk: float = _f(2.0, "weight of lane keeping in EPDMS")
    weight_hc: float = _f(2.0, "weight of history comfort in EPDMS")
    weight_ec: float = _f(2.0, "weight of two-frame extended comfort in EPDMS (dropped when EC is NaN)")
    # --- geometry / simulation -----------------------------------------------------------------------
    dt: float = _f(0.1, "simulation / scoring step, s")
    num_steps: int = _f(40, "simulated steps (41 states incl. t0)")
    # --- NC / TTC ------------------------------------------------------------------------------------
    stopped_speed_threshold: float = _f(5e-3, "TTC: ego speed below which a step is skipped, m/s")
    collision_stopped_speed: float = _f(0.05, "NC: ego / track speed at or below which it counts as stopped, m/s")
    static_collision_score: float = _f(0.5, "NC value of an at-fault contact with a static object")
    ttc_future_steps: tuple[int, ...] = _f((0, 3, 6, 9), "TTC forward projections, in 0.1 s steps")
    ttc_last_step_v1: int = _f(40, "v1.1 TTC loops t = 0..this (uses the 5 s observation)")
    ttc_last_step_v2: int = _f(31, "HEAD TTC loops t = 0..this")
    ahead_angle_deg: float = _f(30.0, "is_agent_ahead angle bound, degrees")
    behind_angle_deg: float = _f(150.0, "is_agent_behind angle bound, degrees")
    # --- DDC -----------------------------------------------------------------------------------------
    ddc_horizon_steps: int = _f(10, "DDC sliding window, steps (1 s)")
    ddc_compliance_threshold: float = _f(2.0, "DDC: max oncoming progress for 1.0, m")
    ddc_violation_threshold: float = _f(6.0, "DDC: max oncoming progress for 0.5, m")
    # --- EP ------------------------------------------------------------------------------------------
    progress_distance_threshold: float = _f(5.0, "EP: below this normaliser every EP is 1, m")
    # --- LK ------------------------------------------------------------------------------------------
    lane_keeping_deviation: float = _f(0.5, "LK: centre-to-centerline distance counted as deviating, m")
    lane_keeping_steps: int = _f(20, "LK: consecutive deviating steps (2 s) that fail lane keeping")
    # --- EC ------------------------------------------------------------------------------------------
    ec_max_rms_acceleration: float = _f(0.7, "EC bound on RMS acceleration difference, m/s^2")
    ec_max_rms_jerk: float = _f(0.5, "EC bound on RMS jerk difference, m/s^3")
    ec_max_rms_yaw_rate: float = _f(0.1, "EC bound on RMS yaw-rate difference, rad/s")
    ec_max_rms_yaw_accel: float = _f(0.1, "EC bound on RMS yaw-acceleration difference, rad/s^2")
    # --- map index -----------------------------------------------------------------------------------
    map_cell_size: float = _f(1.0, "map index grid cell size, m (affects speed and memory only, never results)")
    # --- PDM-Closed ----------------------------------------------------------------------------------
    pdm_fallback_target_speed: float = _f(
        15.0, "PDM-Closed target speed when the map has no speed limit (NAVSIM fallback_target_velocity), m/s"
    )
    pdm_speed_fractions: tuple[float, ...] = _f((0.2, 0.4, 0.6, 0.8, 1.0), "PDM-Closed IDM speed-limit fractions")
    pdm_lateral_offsets: tuple[float, ...] = _f(
        (0.0, -1.0, 1.0),
        "PDM-Closed proposal paths: centerline lateral offsets, m, in NAVSIM's proposal order (centerline first; "
        "ties in the proposal score go to the first)",
    )
    pdm_min_gap: float = _f(1.0, "IDM minimum gap to the lead agent, m")
    pdm_headway: float = _f(1.5, "IDM headway time, s")
    pdm_accel_max: float = _f(1.5, "IDM max acceleration, m/s^2")
    pdm_decel_max: float = _f(3.0, "IDM max deceleration, m/s^2")
    pdm_cache_size: int = _f(64, "scenes whose precomputed structures / references are kept (LRU, ~4.5 MB each)")

    def __hash__(self) -> int:
        """Hash of the field values, computed once per instance (the config keys the scorer's per-scene caches,
        looked up several times per call)."""
        cached = self.__dict__.get("_hash")
        if cached is None:
            cached = hash(tuple(getattr(self, f.name) for f in fields(self)))
            object.__setattr__(self, "_hash", cached)
        return cached

    def __getstate__(self) -> dict:
        """Pickled state without the cached hash (recomputed where it is unpickled)."""
        return {k: v for k, v in self.__dict__.items() if k != "_hash"}
