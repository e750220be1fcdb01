"""Behavioral Diagnostics (Curious-VLA "Narrow Policy" metrics) over k sampled trajectories per scene.

For N scenes with k sampled (8, 3) trajectories each and the ground truth (8, 3), all in the
ego rear-axle frame at t0 (metres), displacement errors use the x, y columns only:

* **Quality@k**: minADE / minFDE to the GT over the k samples (lower is better).
* **Diversity@k**: mean pairwise ADE / FDE over the k (k - 1) / 2 sample pairs (higher is more
  diverse; NaN for k = 1).
* **Performance@k**: mean PDMS (NAVSIM v1.1, 0..1 scale) of the k samples.

Scene-level values are averaged over scenes (plain means, like the paper's table).
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def _displacements(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 8) Euclidean x, y distances between (..., 8, >=2) trajectories."""
    return np.linalg.norm(a[..., :2] - b[..., :2], axis=-1)


def per_scene_diagnostics(samples: np.ndarray, gt: np.ndarray, pdms: np.ndarray | None = None, k: int | None = None) -> pd.DataFrame:
    """Diagnostics of each scene.

    Args:
        samples: (N, K, 8, 3) sampled trajectories (K >= k); only the first ``k`` are used.
        gt: (N, 8, 3) ground-truth trajectories.
        pdms: optional (N, K) PDMS of the samples.
        k: samples per scene to use (default all K).

    Returns:
        N rows: ``min_ade, min_fde, mean_pade, mean_pfde`` (metres) and ``mean_pdms`` (NaN without ``pdms``).
    """
    samples = np.asarray(samples, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if samples.ndim != 4 or samples.shape[2:] != (8, 3) or gt.shape != (samples.shape[0], 8, 3):
        raise ValueError(f"samples must be (N, K, 8, 3) and gt (N, 8, 3), got {samples.shape} and {gt.shape}")
    k = samples.shape[1] if k is None else int(k)
    if not 1 <= k <= samples.shape[1]:
        raise ValueError(f"k must be in 1..{samples.shape[1]}, got {k}")
    s = samples[:, :k]
    to_gt = _displacements(s, gt[:, None])  # (N, k, 8)
    out = {"min_ade": to_gt.mean(axis=-1).min(axis=1), "min_fde": to_gt[..., -1].min(axis=1)}
    i, j = np.triu_indices(k, 1)
    if len(i):
        pair = _displacements(s[:, i], s[:, j])  # (N, P, 8)
        out["mean_pade"] = pair.mean(axis=-1).mean(axis=1)
        out["mean_pfde"] = pair[..., -1].mean(axis=1)
    else:
        out["mean_pade"] = out["mean_pfde"] = np.full(len(s), np.nan)
    if pdms is None:
        out["mean_pdms"] = np.full(len(s), np.nan)
    else:
        pdms = np.asarray(pdms, dtype=np.float64)
        if pdms.shape != samples.shape[:2]:
            raise ValueError(f"pdms must be (N, K) = {samples.shape[:2]}, got {pdms.shape}")
        out["mean_pdms"] = pdms[:, :k].mean(axis=1)
    return pd.DataFrame(out)


def behavioral_diagnostics(samples: np.ndarray, gt: np.ndarray, pdms: np.ndarray | None = None, k: int | None = None) -> dict[str, float]:
    """Scene means of :func:`per_scene_diagnostics`, plus ``k`` and ``num_scenes``."""
    table = per_scene_diagnostics(samples, gt, pdms, k)
    summary = {name: float(table[name].mean()) if table[name].notna().any() else float("nan") for name in table.columns}
    summary["k"] = int(np.asarray(samples).shape[1] if k is None else k)
    summary["num_scenes"] = int(len(table))
    return summary


def diagnostics_from_scores(scores: pd.DataFrame, k: int, kinds: tuple[str, ...] = ("intra", "inter")) -> dict[str, float]:
    """Behavioral Diagnostics of a ``scores`` table (one row per candidate plus ``kind="human"`` GT rows).

    Per token, the first ``k`` candidates of ``kinds`` (in table order) are the samples and the
    human row is the GT; tokens with fewer than ``k`` candidates or no human row are left out.
    Each ``poses`` value holds 24 numbers (the Arrow fixed-size list) or an (8, 3) array.
    """
    poses = np.stack([np.asarray(p, dtype=np.float64).reshape(8, 3) for p in scores["poses"]])
    score = scores["pdms"].to_numpy(np.float64)
    is_human = (scores["kind"] == "human").to_numpy()
    is_sample = scores["kind"].isin(kinds).to_numpy()
    samples, gts, pdms = [], [], []
    for rows in scores.groupby("token", sort=False).indices.values():
        human = rows[is_human[rows]]
        cand = rows[is_sample[rows]][:k]
        if len(human) == 0 or len(cand) < k:
            continue
        samples.append(poses[cand])
        gts.append(poses[human[0]])
        pdms.append(score[cand])
    if not samples:
        raise ValueError(f"no token has a human row and at least {k} candidates of kinds {kinds}")
    return behavioral_diagnostics(np.stack(samples), np.stack(gts), np.stack(pdms), k)

