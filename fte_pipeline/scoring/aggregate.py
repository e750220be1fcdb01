"""Sub-metric aggregation: EP normalisation, PDMS v1.1, EPDMS (HEAD) and the human penalty filter."""

from __future__ import annotations

import numpy as np

from fte_pipeline.scoring.config import ScorerConfig

#: Sub-metric columns subject to the HEAD human penalty filter (EP is never filtered or re-normalised).
FILTERED_COLUMNS = ("nc", "dac", "ddc", "tlc", "ttc", "lk", "hc", "ec")


def ego_progress_v2(
    raw: np.ndarray, mult: np.ndarray, ref_raw: float, ref_mult: float, config: ScorerConfig
) -> np.ndarray:
    """(K,) HEAD EP: pairwise with the reference, Z = max(raw * NC*DAC*DDC*TLC), clip(raw / Z, 0, 1) if Z > 5 m."""
    z = np.maximum(raw * mult, ref_raw * ref_mult)
    with np.errstate(invalid="ignore", divide="ignore"):
        ep = np.clip(raw / z, 0.0, 1.0)
    return np.where(z > config.progress_distance_threshold, ep, 1.0)


def ego_progress_v1(
    raw: np.ndarray, mult: np.ndarray, ref_raw: float, ref_mult: float, config: ScorerConfig
) -> np.ndarray:
    """(K,) v1.1 EP: masked = raw * NC*DAC; masked / max(masked, reference) if that max > 5 m else 1 (0 if masked out)."""
    masked = raw * mult
    z = np.maximum(masked, ref_raw * ref_mult)
    with np.errstate(invalid="ignore", divide="ignore"):
        ep = masked / z
    return np.where(z > config.progress_distance_threshold, ep, np.where(mult == 0, 0.0, 1.0))


def pdms_v1(
    nc: np.ndarray, dac: np.ndarray, ep: np.ndarray, ttc: np.ndarray, c: np.ndarray, config: ScorerConfig
) -> np.ndarray:
    """(K,) PDMS v1.1 = NC * DAC * (5 EP + 5 TTC + 2 C) / 12."""
    w = config.weight_ep + config.weight_ttc + config.weight_c
    return nc * dac * (config.weight_ep * ep + config.weight_ttc * ttc + config.weight_c * c) / w


def epdms(cols: dict[str, np.ndarray], config: ScorerConfig) -> np.ndarray:
    """(K,) EPDMS = NC*DAC*DDC*TLC * (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16, EC dropped (/14) where NaN."""
    mult = cols["nc"] * cols["dac"] * cols["ddc"] * cols["tlc"]
    weighted = (
        config.weight_ep * cols["ep"] + config.weight_ttc * cols["ttc"]
        + config.weight_lk * cols["lk"] + config.weight_hc * cols["hc"]
    )
    total = config.weight_ep + config.weight_ttc + config.weight_lk + config.weight_hc
    has_ec = ~np.isnan(cols["ec"])
    weighted = np.where(has_ec, weighted + config.weight_ec * np.nan_to_num(cols["ec"]), weighted)
    total = np.where(has_ec, total + config.weight_ec, total)
    return mult * weighted / total


def apply_human_filter(cols: dict[str, np.ndarray], human: dict[str, float]) -> dict[str, np.ndarray]:
    """Copy of ``cols`` with every FILTERED_COLUMNS column set to 1 where the human's value is exactly 0."""
    out = dict(cols)
    for name in FILTERED_COLUMNS:
        if human.get(name) == 0.0:
            out[name] = np.where(np.isnan(cols[name]), cols[name], 1.0)
    return out
