"""Best-of-N PDMS over N sampling runs (the released ``navsim_eval/best_of_n_pdms.py`` rules).

Each run is a NAVSIM result CSV (``valid, token, no_at_fault_collisions, drivable_area_compliance,
ego_progress, time_to_collision_within_bound, history_comfort`` ...). Per file: keep rows with
``valid == True`` whose token contains neither "average" nor "score" (case-insensitive) and compute
``pdms_score = NC * DAC * (5 EP + 5 TTC + 2 HC) / 12``. Across files: keep the highest-``pdms_score`` row
per token; the result is the mean over tokens, appended as a row ``token = "average_best_of_n"`` holding
the numeric column means. CSVs are written with ``%.6f``.

Our own ``scores`` tables work too: pass them with ``score_column="pdms"`` (or ``"epdms"``, ``"sdr"``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Iterable

import numpy as np
import pandas as pd

from fte_pipeline.scoring.reward import released_pdms

REQUIRED_COLUMNS = (
    "valid",
    "token",
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "history_comfort",
)
AVERAGE_TOKEN = "average_best_of_n"


#: NAVSIM result-CSV column -> our score column name.
NAVSIM_TO_SHORT = {
    "no_at_fault_collisions": "nc",
    "drivable_area_compliance": "dac",
    "ego_progress": "ep",
    "time_to_collision_within_bound": "ttc",
    "history_comfort": "hc",
}


def pdms_v1(frame: pd.DataFrame) -> np.ndarray:
    """(R,) ``NC * DAC * (5 EP + 5 TTC + 2 HC) / 12`` from NAVSIM column names."""
    return released_pdms({short: frame[long] for long, short in NAVSIM_TO_SHORT.items()})


def load_run_csv(path: str | Path) -> pd.DataFrame:
    """One run's per-token rows: valid, not a summary row, with a ``pdms_score`` column."""
    frame = pd.read_csv(path, dtype={"token": str})
    missing = [c for c in REQUIRED_COLUMNS if c not in frame.columns]
    if missing:
        raise ValueError(f"{path}: result CSV lacks columns {missing}")
    valid = frame["valid"].astype(str).str.lower() == "true"
    summary = frame["token"].str.contains("average|score", case=False, regex=True, na=True)
    frame = frame[valid & ~summary].copy()
    frame["pdms_score"] = pdms_v1(frame)
    return frame


def best_of_n(runs: Iterable[pd.DataFrame], score_column: str = "pdms_score") -> pd.DataFrame:
    """The best row per token over all runs (highest ``score_column``; ties: the earlier run), plus the average row."""
    frame = pd.concat(list(runs), ignore_index=True)
    if score_column not in frame.columns:
        raise KeyError(f"runs lack the score column {score_column!r}")
    best = frame.sort_values(score_column, ascending=False, kind="stable").drop_duplicates("token", keep="first")
    means = best.select_dtypes(include="number").mean()
    average = pd.DataFrame([{**means.to_dict(), "token": AVERAGE_TOKEN}])
    return pd.concat([best, average], ignore_index=True)


def main(argv: list[str] | None = None) -> int:
    """``python -m fte_pipeline.rl.best_of_n RUN.csv ... --out best_of_n.csv``."""
    parser = argparse.ArgumentParser(prog="python -m fte_pipeline.rl.best_of_n", description="Best-of-N PDMS over sampling runs")
    parser.add_argument("csvs", nargs="+", type=Path, help="NAVSIM result CSVs, one per sampling run")
    parser.add_argument("--out", type=Path, required=True, help="output CSV")
    args = parser.parse_args(argv)
    result = best_of_n(load_run_csv(p) for p in args.csvs)
    result.to_csv(args.out, index=False, float_format="%.6f")
    score = float(result.loc[result["token"] == AVERAGE_TOKEN, "pdms_score"].iloc[0])
    print(f"best-of-{len(args.csvs)} PDMS = {score:.6f} over {len(result) - 1} tokens -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
