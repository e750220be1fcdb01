"""Spanning Driving Reward (SDR) of Curious-VLA and the released text-reward entry point.

SDR reshapes the PDM sub-scores with a focal transform ``f(x, g) = 1 - (1 - x)^g`` (x clipped to
[0, 1]) and a weighted mean, behind safety gates:

    SDR = gate(C) * sum_m w_m * f(m, g_m) / sum_m w_m,   clipped to [0, 1]

Two variants (``SDR_VARIANTS``):

* ``"pdms"`` - exactly the released reward server (``calculate_scaled_pdms``): gates NC, DAC as a
  *hard* gate (0 if any gate is 0, else 1; NC = 0.5 passes unscaled), terms EP, TTC, HC
  (``history_comfort``, the key the released server reads), weights 5, 5, 2, gammas 0.6, 0.6, 1.0.
* ``"epdms"`` - the paper's EPDMS form (supplement, "Details on Span Driving Reward"): gates
  C' = NC, DAC, DDC, TLC multiplied as in the paper's equation (a 0.5 NC or DDC halves the
  reward), terms M' = EP, TTC, HC, LK, weights 5, 5, 2, 2, gammas 0.5, 0.5, 1.0, 1.0 (EC removed).

A row whose gates are not 0 but that lacks a term (NaN) gets NaN; a row with ``valid == False``
gets the documented zero score (what the released reward returns for unparseable output).

The text entry point (:func:`text_rewards`) mirrors the released ``compute_score_fast``: parse the
model answer after the ``"future_trajectory"`` key, de-normalize with the step-wise statistics,
score by token, and return ``{"overall", "format", "accuracy", "pdms"}`` per sample.
"""

from __future__ import annotations

import json
import logging
import urllib.error
import urllib.request
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from fte_pipeline.scene.trajectory_text import TrajectoryStats, text_to_trajectory
from fte_pipeline.scene.datatypes import Scene

log = logging.getLogger("fte.reward")


@dataclass(frozen=True)
class SDRVariant:
    """One SDR definition over sub-score columns.

    Attributes:
        name: variant key in ``SDR_VARIANTS``.
        gates: multiplicative sub-scores (column names of the score table).
        gate_mode: "hard" (0 if any gate is 0, else 1: the released code) or "product" (the
            product of the gate values: the paper's equation).
        terms: weighted sub-scores, each focal-transformed.
        weights: one weight per term.
        gammas: one focal exponent per term.
    """

    name: str
    gates: tuple[str, ...]
    gate_mode: str
    terms: tuple[str, ...]
    weights: tuple[float, ...]
    gammas: tuple[float, ...]

    @property
    def columns(self) -> tuple[str, ...]:
        return self.gates + self.terms


SDR_VARIANTS: dict[str, SDRVariant] = {
    "pdms": SDRVariant("pdms", ("nc", "dac"), "hard", ("ep", "ttc", "hc"), (5.0, 5.0, 2.0), (0.6, 0.6, 1.0)),
    "epdms": SDRVariant(
        "epdms", ("nc", "dac", "ddc", "tlc"), "product", ("ep", "ttc", "hc", "lk"), (5.0, 5.0, 2.0, 2.0), (0.5, 0.5, 1.0, 1.0)
    ),
}


def get_variant(variant: str | SDRVariant) -> SDRVariant:
    """The variant object for a name ("pdms" / "epdms") or the object itself."""
    if isinstance(variant, SDRVariant):
        return variant
    if variant not in SDR_VARIANTS:
        raise ValueError(f"unknown SDR variant {variant!r}; known: {sorted(SDR_VARIANTS)}")
    return SDR_VARIANTS[variant]


def focal(x: np.ndarray, gamma: float) -> np.ndarray:
    """``1 - (1 - clip(x, 0, 1))^gamma``, element-wise (NaN stays NaN)."""
    return 1.0 - (1.0 - np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)) ** gamma


def spanning_driving_reward(scores: pd.DataFrame | Mapping[str, Any], variant: str | SDRVariant = "pdms") -> np.ndarray:
    """SDR for every row of a score table.

    Args:
        scores: a DataFrame (or mapping of column -> (K,) array) holding the variant's gate and term
            columns (``nc, dac, ddc, tlc, ep, ttc, hc, lk`` as produced by the scorer), optionally ``valid``.
        variant: "pdms" (released server, default) or "epdms" (paper), or an ``SDRVariant``.

    Returns:
        (K,) float64 SDR in [0, 1]; 0 where a gate is 0 or ``valid`` is False, NaN where a needed
        sub-score is NaN and no gate is 0.
    """
    v = get_variant(variant)
    missing = [c for c in v.columns if c not in scores]
    if missing:
        raise KeyError(f"SDR variant {v.name!r} needs score columns {missing}")
    gates = np.stack([np.asarray(scores[c], dtype=np.float64) for c in v.gates], axis=0)
    terms = np.stack([np.asarray(scores[c], dtype=np.float64) for c in v.terms], axis=0)
    weights = np.asarray(v.weights)[:, None]
    gammas = np.asarray(v.gammas)[:, None]
    shaped = (weights * (1.0 - (1.0 - np.clip(terms, 0.0, 1.0)) ** gammas)).sum(axis=0) / weights.sum()
    if v.gate_mode == "hard":
        factor = np.where(np.isnan(gates).any(axis=0), np.nan, 1.0)
    elif v.gate_mode == "product":
        factor = np.clip(gates, 0.0, 1.0).prod(axis=0)
    else:
        raise ValueError(f"SDR variant {v.name!r}: gate_mode must be 'hard' or 'product', got {v.gate_mode!r}")
    sdr = np.clip(factor * shaped, 0.0, 1.0)
    sdr = np.where((gates == 0.0).any(axis=0), 0.0, sdr)
    if "valid" in scores:
        sdr = np.where(np.asarray(scores["valid"], dtype=bool), sdr, 0.0)
    return sdr


def released_pdms(scores: pd.DataFrame | Mapping[str, Any]) -> np.ndarray:
    """(K,) the released server's ``pdms``: ``NC * DAC * (5 EP + 5 TTC + 2 HC) / 12`` over the HEAD sub-scores.

    This is the raw score the released ADAS and best-of-N scripts read; it differs from the PDMS v1.1
    column ``pdms`` (v1.1 NC / EP / TTC and comfort C). Invalid rows (``valid == False``) give 0.
    """
    f = {c: np.asarray(scores[c], dtype=np.float64) for c in ("nc", "dac", "ep", "ttc", "hc")}
    value = f["nc"] * f["dac"] * (5.0 * f["ep"] + 5.0 * f["ttc"] + 2.0 * f["hc"]) / 12.0
    if "valid" in scores:
        value = np.where(np.asarray(scores["valid"], dtype=bool), value, 0.0)
    return value


def score_with_sdr(
    scene: Scene,
    candidates: np.ndarray,
    reference: np.ndarray | None = None,
    config: Any = None,
    variant: str | SDRVariant = "pdms",
) -> pd.DataFrame:
    """Scores (K, 8, 3) ego-frame candidates of one scene and appends an ``sdr`` column.

    One vectorized call of :func:`fte_pipeline.scoring.api.score_trajectories`; raises its
    ``ScoringInputError`` for scenes that cannot be scored (no drivable area / route).
    """
    from fte_pipeline.scoring.api import score_trajectories

    table = score_trajectories(scene, candidates, reference=reference, config=config)
    table["sdr"] = spanning_driving_reward(table, variant)
    return table


# ----------------------------------------------------------------------------------------------
# Text reward (released ``navsim_reward_text.compute_score_fast`` behaviour)

#: (token, poses (B, 8, 3) metres/radians) -> (B, 2) array of (released pdms, sdr), like the server's
#: ``pdms`` / ``pdms_scaled``.
GroupScorer = Callable[[str, np.ndarray], np.ndarray]


def local_group_scorer(scenes: Mapping[str, Scene], config: Any = None, variant: str | SDRVariant = "pdms") -> GroupScorer:
    """A :data:`GroupScorer` that scores in-process against ``scenes`` (token -> Scene)."""

    def score(token: str, poses: np.ndarray) -> np.ndarray:
        if token not in scenes:
            raise KeyError(f"unknown scene token {token!r}")
        table = score_with_sdr(scenes[token], poses, config=config, variant=variant)
        return np.stack([released_pdms(table), table["sdr"].to_numpy(np.float64)], axis=1)

    return score


def http_group_scorer(base_url: str = "http://127.0.0.1:8901", timeout_s: float = 120.0, retries: int = 3) -> GroupScorer:
    """A :data:`GroupScorer` that POSTs to a scoring server's ``/score_group`` (ours or the released one)."""

    def score(token: str, poses: np.ndarray) -> np.ndarray:
        body = json.dumps({"token": token, "poses": np.asarray(poses, dtype=np.float64).tolist(), "verbose": False}).encode()
        request = urllib.request.Request(
            base_url.rstrip("/") + "/score_group", data=body, headers={"Content-Type": "application/json"}
        )
        last: Exception | None = None
        for _ in range(max(1, retries)):
            try:
                with urllib.request.urlopen(request, timeout=timeout_s) as response:
                    rows = json.loads(response.read())
                return np.array([[r["pdms"], r["pdms_scaled"]] for r in rows], dtype=np.float64).reshape(-1, 2)
            except urllib.error.HTTPError as exc:
                if 400 <= exc.code < 500:  # unknown token, bad trajectory: retrying will not help
                    raise ValueError(f"scoring server {base_url}: {exc.code} {exc.read().decode(errors='replace')}") from exc
                last = exc
            except OSError as exc:
                last = exc
        raise ConnectionError(f"scoring server {base_url}: /score_group failed for token {token!r}: {last}")

    return score


def text_rewards(
    samples: Sequence[Mapping[str, Any]], score_group: GroupScorer, stats: TrajectoryStats
) -> list[dict[str, float]]:
    """Rewards for decoded model answers, the released ``compute_score_fast`` way, batched by token.

    Args:
        samples: dicts with ``response`` (answer text) and ``ground_truth`` (a dict with ``token``).
        score_group: a :data:`GroupScorer` (in-process or HTTP).
        stats: the step-wise normalization statistics of the trajectory text (the parser and
            de-normalization are :mod:`fte_pipeline.scene.trajectory_text`, the released rules).

    Returns:
        One dict per sample: ``{"overall": sdr, "format": 1.0, "accuracy": sdr, "pdms": pdms}`` (``pdms`` as
        the released server defines it, :func:`released_pdms`);
        all four are 0 when the answer does not parse into 8 poses or its token cannot be scored.
    """
    out = [{"overall": 0.0, "format": 0.0, "accuracy": 0.0, "pdms": 0.0} for _ in samples]
    by_token: dict[str, list[tuple[int, np.ndarray]]] = {}
    for i, sample in enumerate(samples):
        poses = text_to_trajectory(str(sample.get("response", "")), stats)
        token = (sample.get("ground_truth") or {}).get("token")
        if poses is not None and isinstance(token, str) and np.isfinite(poses).all():
            by_token.setdefault(token, []).append((i, poses))
    for token in sorted(by_token):
        items = by_token[token]
        try:
            scored = score_group(token, np.stack([p for _, p in items]))
        except Exception as exc:  # unknown token, unscorable scene, server down: zero reward, as released
            log.warning("text reward: %d samples of token %s get 0: %s", len(items), token, exc)
            continue
        for (i, _), (pdms, sdr) in zip(items, scored):
            pdms = 0.0 if np.isnan(pdms) else float(pdms)
            sdr = 0.0 if np.isnan(sdr) else float(sdr)
            out[i] = {"overall": sdr, "format": 1.0, "accuracy": sdr, "pdms": pdms}
    return out
