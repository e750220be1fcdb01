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


def columns_from_raw(
    raw: dict[str, np.ndarray], r: dict[str, float], r_v1: dict[str, float], config: ScorerConfig,
    human: dict[str, float] | None,
) -> dict[str, np.ndarray]:
    """Score columns of the candidates from their raw metrics (``metrics.evaluate.raw_metrics``), the HEAD / v1.1
    references' (r, r_v1) and the human's (None: no filter): the readable numpy form of
    ``fused._columns_kernel``, which the scorer runs (tests check both agree bit for bit)."""
    mult_v2 = raw["nc"] * raw["dac"] * raw["ddc"] * raw["tlc"]
    ref_mult_v2 = r["nc"] * r["dac"] * r["ddc"] * r["tlc"]
    cols = {k: raw[k] for k in ("nc", "dac", "ddc", "tlc", "ttc", "c", "hc", "lk", "ec", "nc_v1", "ddc_v1", "ttc_v1")}
    cols["dac_v1"], cols["c_v1"] = raw["dac"], raw["c"]
    cols["ep"] = ego_progress_v2(raw["progress"], mult_v2, r["progress"], ref_mult_v2, config)
    cols["ep_v1"] = ego_progress_v1(
        raw["progress"], raw["nc_v1"] * raw["dac"], r_v1["progress"], r_v1["nc_v1"] * r_v1["dac"], config
    )
    cols["pdms"] = pdms_v1(cols["nc_v1"], cols["dac_v1"], cols["ep_v1"], cols["ttc_v1"], cols["c_v1"], config)
    if human is not None:
        cols = apply_human_filter(cols, human)
    cols["epdms"] = epdms(cols, config)
    return cols
