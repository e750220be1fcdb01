"""Adaptive Diversity-Aware Sampling (ADAS): keep the scenes whose rollout rewards are diverse enough for GRPO.

Input: a table of offline rollouts, one row per rollout: ``token, pdms, pdms_scaled`` (the released
``adas_scores.csv``; ``pdms_scaled`` is the SDR). Steps (the released ``EasyR1/scripts/adas/*``, paper
Algorithm 1 / Eq. adas_filter):

1. :func:`merge_rollouts` - concatenate CSVs, drop rows whose ``valid`` column (if any) is not "true" and
   the ``average_all_frames`` summary row, cast the metric columns to numbers.
2. :func:`group_stats` - per token: ``group_size`` (rollouts found), ``pdms_mean``, ``pdms_std`` (sample,
   ddof = 1), ``pdms_range`` (max - min), and the same three for ``pdms_scaled``.
3. :func:`adas_filter` - on the RAW ``pdms_*`` columns:

   * stage 1: ``pdms_std > std_threshold`` (0.01);
   * stage 2: ``pdms_range > 1e-6``; ``p_est = pdms_mean / pdms_range`` (not (mean - min) / range, so it
     can exceed 1 and fail); ``diversity = p_est^G + (1 - p_est)^G`` (the chance that a GRPO group of G
     rollouts is all-success or all-failure); keep ``diversity < eps_div``;
   * stage 3 (confidence): ``k = round(p_est * M)``, ``predicted_std = sqrt(k (M - k) / (M (M - 1))) * range``
     (sample std of a {0, range} group with k successes); keep ``|predicted_std - pdms_std| / pdms_std < eps_conf``.

   ``mode="paper"`` instead applies the paper's inequality literally: ``p = mean / r_max`` and
   ``|sigma - sqrt(p (1 - p)) * range| < eps_conf`` (absolute margin, population Bernoulli std).
   M (``group_size``) is a constant argument, as released, not the per-token count.
4. :func:`write_adas_outputs` - ``group_stats_filtered_{p}.csv`` (the stats columns of kept tokens) and
   ``group_stats_filtered_{p}.txt`` (one token per line, no header: the trainer's ``token_filter_file``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import pandas as pd

#: Columns cast to numbers when rollout CSVs are merged (NAVSIM eval CSVs carry these too).
METRIC_COLUMNS = (
    "pdms",
    "pdms_scaled",
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
    "two_frame_extended_comfort",
    "score",
    "no_ec_epdms",
)
STATS_COLUMNS = (
    "token",
    "group_size",
    "pdms_mean",
    "pdms_std",
    "pdms_range",
    "pdms_scaled_mean",
    "pdms_scaled_std",
    "pdms_scaled_range",
)
#: File-name parts the released merge step skips (its own outputs and backups).
SKIPPED_NAME_PARTS = ("tmp_filtered", "group_stats", "generations_full", "_bak")


@dataclass(frozen=True)
class ADASConfig:
    """ADAS thresholds (released defaults of ``pipeline.py``)."""

    eps_div: float = field(default=0.1, metadata={"help": "diversity threshold: keep p^G + (1-p)^G below it (-p)"})
    eps_conf: float = field(default=0.1, metadata={"help": "confidence margin on the Bernoulli std (--conf)"})
    group_size: int = field(default=32, metadata={"help": "M, offline rollouts per scene (--group_size)"})
    n_rollout: int = field(default=8, metadata={"help": "G, the GRPO group size (--n_rollout)"})
    std_threshold: float = field(default=0.01, metadata={"help": "stage-1 floor on the sample std of pdms"})
    mode: str = field(default="released", metadata={"help": "'released' (the scripts) or 'paper' (Eq. adas_filter)"})
    r_max: float = field(default=1.0, metadata={"help": "paper mode: p = mean / r_max"})


def merge_rollouts(paths: Iterable[str | Path]) -> pd.DataFrame:
    """Concatenates rollout CSVs (released merge rules); metric columns become float64."""
    frames = []
    for path in sorted(Path(p) for p in paths):
        if any(part in path.name for part in SKIPPED_NAME_PARTS):
            continue
        frame = pd.read_csv(path, dtype={"token": str})
        if "token" not in frame.columns:
            raise ValueError(f"{path}: rollout CSV has no 'token' column (columns: {list(frame.columns)})")
        frames.append(frame)
    if not frames:
        raise ValueError("no rollout CSVs to merge")
    merged = pd.concat(frames, ignore_index=True)
    if "valid" in merged.columns:
        merged = merged[merged["valid"].astype(str).str.lower() == "true"]
    merged = merged[merged["token"] != "average_all_frames"].reset_index(drop=True)
    for col in METRIC_COLUMNS:
        if col in merged.columns:
            merged[col] = pd.to_numeric(merged[col], errors="coerce")
    if "pdms" not in merged.columns and "score" in merged.columns:  # a NAVSIM eval CSV: score is both
        merged["pdms"] = merged["score"]
    if "pdms_scaled" not in merged.columns and "pdms" in merged.columns:
        merged["pdms_scaled"] = merged["pdms"]
    return merged


def group_stats(rollouts: pd.DataFrame) -> pd.DataFrame:
    """Per-token reward statistics (``STATS_COLUMNS``), tokens sorted; needs ``token, pdms, pdms_scaled``."""
    missing = [c for c in ("token", "pdms", "pdms_scaled") if c not in rollouts.columns]
    if missing:
        raise KeyError(f"rollout table lacks columns {missing}")
    frame = rollouts[rollouts["token"] != "average_all_frames"]
    grouped = frame.groupby("token", sort=True)
    out = pd.DataFrame({"group_size": grouped.size()})
    for col in ("pdms", "pdms_scaled"):
        values = grouped[col]
        out[f"{col}_mean"] = values.mean()
        out[f"{col}_std"] = values.std(ddof=1)
        out[f"{col}_range"] = values.max() - values.min()
    return out.reset_index()[list(STATS_COLUMNS)]


def adas_filter(stats: pd.DataFrame, config: ADASConfig = ADASConfig()) -> pd.DataFrame:
    """The stats table plus ``p_est, diversity, predicted_std`` and the boolean ``keep``."""
    mean = stats["pdms_mean"].to_numpy(np.float64)
    std = stats["pdms_std"].to_numpy(np.float64)
    rng = stats["pdms_range"].to_numpy(np.float64)
    g, m = int(config.n_rollout), int(config.group_size)
    with np.errstate(divide="ignore", invalid="ignore"):
        if config.mode == "released":
            p_est = np.where(rng > 1e-6, mean / rng, np.nan)
            k = np.round(p_est * m)
            predicted = np.sqrt(k * (m - k) / (m * (m - 1))) * rng
            confident = np.abs(predicted - std) / std < config.eps_conf
            gates = (std > config.std_threshold) & (rng > 1e-6)
        elif config.mode == "paper":
            p_est = mean / config.r_max
            predicted = np.sqrt(p_est * (1.0 - p_est)) * rng
            confident = np.abs(std - predicted) < config.eps_conf
            gates = np.ones(len(stats), dtype=bool)
        else:
            raise ValueError(f"ADAS mode must be 'released' or 'paper', got {config.mode!r}")
        diversity = p_est**g + (1.0 - p_est) ** g
    out = stats.copy()
    out["p_est"] = p_est
    out["diversity"] = diversity
    out["predicted_std"] = predicted
    out["keep"] = gates & (diversity < config.eps_div) & confident
    return out


def write_adas_outputs(filtered: pd.DataFrame, out_dir: str | Path, eps_div: float) -> tuple[Path, Path]:
    """Writes ``group_stats_filtered_{p}.csv`` and ``.txt`` (kept tokens, one per line) into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    kept = filtered[filtered["keep"]]
    csv_path = out_dir / f"group_stats_filtered_{eps_div:g}.csv"
    txt_path = out_dir / f"group_stats_filtered_{eps_div:g}.txt"
    kept[list(STATS_COLUMNS)].to_csv(csv_path, index=False)
    txt_path.write_text("".join(f"{t}\n" for t in kept["token"]))
    return csv_path, txt_path


def main(argv: list[str] | None = None) -> int:
    """``python -m fte_pipeline.rl.adas --infer-folder DIR [-p 0.1] [--conf 0.1] [--group-size 32]``."""
    parser = argparse.ArgumentParser(prog="python -m fte_pipeline.rl.adas", description=__doc__.splitlines()[0])
    parser.add_argument("--infer-folder", type=Path, required=True, help="folder of rollout CSVs (token,pdms,pdms_scaled)")
    parser.add_argument("-p", "--eps-div", type=float, default=ADASConfig.eps_div)
    parser.add_argument("--conf", type=float, default=ADASConfig.eps_conf)
    parser.add_argument("--group-size", type=int, default=ADASConfig.group_size)
    parser.add_argument("--n-rollout", type=int, default=ADASConfig.n_rollout)
    parser.add_argument("--std-threshold", type=float, default=ADASConfig.std_threshold)
    parser.add_argument("--mode", choices=("released", "paper"), default=ADASConfig.mode)
    args = parser.parse_args(argv)
    config = ADASConfig(args.eps_div, args.conf, args.group_size, args.n_rollout, args.std_threshold, args.mode)
    stats = group_stats(merge_rollouts(args.infer_folder.glob("*.csv")))
    filtered = adas_filter(stats, config)
    csv_path, txt_path = write_adas_outputs(filtered, args.infer_folder, config.eps_div)
    print(f"ADAS: kept {int(filtered['keep'].sum())} of {len(filtered)} tokens -> {txt_path} ({csv_path.name})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
