"""Public scoring API: NAVSIM PDMS (v1.1) and EPDMS (HEAD) for K candidates of one scene in one call.

Columns of the returned DataFrame (one row per candidate, in order), float64 unless noted:
``nc, dac, ddc, tlc, ep, ttc, c, hc, lk, ec`` (HEAD / EPDMS sub-scores, human-filtered when
``ScorerConfig.human_penalty_filter``; ``c`` is v1.1 comfort), ``pdms`` (v1.1), ``epdms`` (HEAD),
``nc_v1, dac_v1, ddc_v1, ep_v1, ttc_v1, c_v1`` (every v1.1 sub-score, never human-filtered: PDMS is
built from them; ``dac`` can differ from ``dac_v1`` only through the HEAD human filter),
``valid`` bool, ``error`` str, ``ep_reference`` str ("pdm_closed" / "given").
Rows with NaN/inf or absurd poses get ``valid=False``, every score 0 and the reason in ``error``.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import Iterable

import numpy as np
import pandas as pd

from fte_pipeline.scene.datatypes import NUM_FUTURE, Scene
from fte_pipeline.scoring import fused, scene_cache
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import SceneContext, ScoringInputError, build_context
from fte_pipeline.scoring.metrics.comfort import extended_comfort
from fte_pipeline.scoring.simulation import simulate_poses

__all__ = ["ScorerConfig", "ScoringInputError", "score_trajectories", "score_columns", "score_human", "simulate_candidates",
           "scene_context", "scene_entry", "pdm_closed_references", "forget_scenes", "SCORE_COLUMNS"]

SCORE_COLUMNS = fused.COLUMNS
#: Largest |x| or |y| (m) accepted in a 4 s trajectory; beyond it a row is invalid.
MAX_ABS_COORD = 1000.0


class _LRU(OrderedDict):
    """Bounded cache; lookups and inserts are locked (a value may be computed twice by racing threads)."""

    def __init__(self):
        super().__init__()
        self._lock = threading.Lock()

    def get_or(self, key, size: int, make):
        with self._lock:
            if key in self:
                self.move_to_end(key)
                return self[key]
        value = make()
        with self._lock:
            value = self.setdefault(key, value)
            while len(self) > max(size, 1):
                self.popitem(last=False)
        return value


_CONTEXTS: _LRU = _LRU()
_BASELINES: _LRU = _LRU()
_REFERENCES: _LRU = _LRU()
_VECTORS: _LRU = _LRU()
_EC_ROW = SCORE_COLUMNS.index("ec")


def forget_scenes(tokens: Iterable[str] | None = None) -> None:
    """Drops the in-memory per-scene structures (contexts, baselines, PDM-Closed references and their raw vectors)
    of ``tokens``
    (None: of every scene), as a fresh process would not have them."""
    drop = None if tokens is None else set(tokens)
    for lru in (_CONTEXTS, _BASELINES, _REFERENCES, _VECTORS):
        with lru._lock:
            for key in [k for k in lru if drop is None or k[0] in drop]:
                del lru[key]


def scene_context(scene: Scene | str, config: ScorerConfig | None = None, cache_dir: str | Path | None = None) -> SceneContext:
    """The per-scene structures, from memory (LRU), else from the persistent cache ``cache_dir``
    (:mod:`scene_cache`, its baselines installed too), else built from ``scene``.

    Memory is keyed by (token, config), as NAVSIM's metric cache is by token: a token names one scene. A process
    that gives a token a different scene (re-ingested with other options, a synthetic test scene) must
    :func:`forget_scenes` it first.

    Raises:
        ScoringInputError: unscorable scene.
        KeyError: ``scene`` is a token that is neither in memory nor (current) in ``cache_dir``.
    """
    config = config or ScorerConfig()
    token = scene if isinstance(scene, str) else scene.token

    def make() -> SceneContext:
        loaded = None if cache_dir is None else scene_cache.load(cache_dir, token, config)
        if loaded is not None:
            _BASELINES.get_or((token, config), config.pdm_cache_size, lambda: dict(loaded[1]))
            return loaded[0]
        if isinstance(scene, str):
            raise KeyError(f"scene {token}: not in the scorer's memory nor in the scene cache {cache_dir}")
        return build_context(scene, config)

    return _CONTEXTS.get_or((token, config), config.pdm_cache_size, make)


def scene_entry(scene: Scene, config: ScorerConfig | None = None) -> tuple[SceneContext, dict[str, dict]]:
    """(context, raw metrics of every baseline rollout) of ``scene``: what :func:`scene_cache.save` stores."""
    config = config or ScorerConfig()
    ctx = scene_context(scene, config)
    return ctx, dict(_baselines(scene, ctx, config, need_pdm_closed=True))


def simulate_candidates(scene: Scene, candidates: np.ndarray, config: ScorerConfig | None = None) -> np.ndarray:
    """(K, 41, 11) LQR + bicycle rollouts of (K, 8, 3) ego-frame candidates (e.g. to pass as a later frame's
    ``previous_states``)."""
    ctx = scene_context(scene, config)
    return simulate_poses(np.asarray(candidates, dtype=np.float64), ctx.start)


def _baselines(scene: Scene | str, ctx: SceneContext, config: ScorerConfig, need_pdm_closed: bool) -> dict[str, dict]:
    """Raw metrics (scalars) of the per-scene baseline rollouts, simulated and scored together and cached per
    (token, config): "pdm_closed" / "pdm_closed_v1" (the HEAD / v1.1 EP references, each planned with its
    version's rules) and "human" (the logged future, for the penalty filter); all scored without history
    (HC 1), as NAVSIM does."""
    key = (ctx.token, config)
    cached = _BASELINES.get_or(key, config.pdm_cache_size, dict)
    wanted = (("pdm_closed", need_pdm_closed), ("pdm_closed_v1", need_pdm_closed), ("human", config.human_penalty_filter))
    missing = [name for name, need in wanted if need and name not in cached]
    if missing and isinstance(scene, str):
        raise KeyError(f"scene {scene}: baselines {missing} are not cached; score it with its Scene")
    if missing:
        refs = _reference_paths(ctx, config) if {"pdm_closed", "pdm_closed_v1"} & set(missing) else {}
        human = np.asarray(scene.ego.future_poses, dtype=np.float64)[None]
        paths = {"pdm_closed": lambda: refs["head"], "pdm_closed_v1": lambda: refs["v1"],
                 "human": lambda: fused.reference_poses(human, ctx.start)[0]}
        _, raw = fused.raw_of_references(ctx, np.stack([paths[name]() for name in missing]), config, use_history=False)
        m = fused.raw_dict(raw)
        for i, name in enumerate(missing):
            cached[name] = {k: float(v[i]) for k, v in m.items()}
    return cached


def _reference_paths(ctx: SceneContext, config: ScorerConfig) -> dict[str, np.ndarray]:
    """PDM-Closed's EP reference paths of the scene of ``ctx`` (:func:`~fte_pipeline.scoring.pdm_closed.pdm_closed_paths`),
    planned once per (token, config) and cached; read-only."""
    from fte_pipeline.scoring.pdm_closed import pdm_closed_paths

    return _REFERENCES.get_or((ctx.token, config), config.pdm_cache_size, lambda: pdm_closed_paths(ctx, config))


def pdm_closed_references(scene: Scene, config: ScorerConfig | None = None) -> dict[str, np.ndarray]:
    """{"v1": (41, 3), "head": (41, 3)}: PDM-Closed's EP reference poses of ``scene`` for each NAVSIM version, the
    same arrays the scorer measures ego progress against (planned once per scene and config; do not modify)."""
    config = config or ScorerConfig()
    return _reference_paths(scene_context(scene, config), config)


def _given_reference(ctx: SceneContext, config: ScorerConfig, reference: np.ndarray) -> dict[str, float]:
    _, raw = fused.raw_of_poses(ctx, reference[None], config, use_history=False)
    return {k: float(v[0]) for k, v in fused.raw_dict(raw).items()}


def _row_errors(finite: np.ndarray, absurd: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(K,) valid and the per-row error strings of :func:`fused.row_flags` (absurd decides only for finite rows)."""
    valid = finite & ~absurd
    if valid.all():
        return valid, []
    errors = [
        "" if f and not a else ("non-finite pose value (NaN/inf)" if not f else f"pose beyond {MAX_ABS_COORD:g} m")
        for f, a in zip(finite, absurd)
    ]
    return valid, errors


def score_trajectories(*args, **kwargs) -> pd.DataFrame:
    """:func:`score_columns` (same arguments) as a K-row DataFrame with the module docstring's columns."""
    return pd.DataFrame(score_columns(*args, **kwargs))


def score_columns(
    scene: Scene | str,
    candidates: np.ndarray,
    reference: np.ndarray | None = None,
    config: ScorerConfig | None = None,
    *,
    previous_states: np.ndarray | None = None,
    previous_dt: float = 0.5,
    cache_dir: str | Path | None = None,
) -> dict[str, np.ndarray]:
    """Scores (K, 8, 3) ego-frame candidates (x, y, heading at 0.5..4.0 s, rear axle) of ``scene``; returns
    the module docstring's columns as (K,) arrays (no DataFrame: the per-call path of the reward server).

    Args:
        scene: the Scene, or only its token when its structures are in memory or in ``cache_dir``.
        cache_dir: a persistent scene cache (:mod:`scene_cache`) read, never written, on a memory miss.
        reference: (8, 3) EP normalisation reference (both versions); None -> PDM-Closed, planned per NAVSIM
            version (v1.1 rules for ``ep_v1`` / PDMS, HEAD rules for ``ep`` / EPDMS), cached per token.
        previous_states: (K, 41, 11) simulated states of the same candidates' previous-frame rollouts
            (e.g. ``simulate_candidates`` on the scene ``previous_dt`` s earlier) -> EC; else EC is NaN.
    Raises:
        ValueError: candidates not shaped (K, 8, 3) / reference not (8, 3).
        ScoringInputError: the scene has no drivable area or no route centerline.
        KeyError: ``scene`` is a token whose structures are not cached.
    """
    config = config or ScorerConfig()
    token = scene if isinstance(scene, str) else scene.token
    cand = np.asarray(candidates, dtype=np.float64)
    if cand.ndim != 3 or cand.shape[1:] != (NUM_FUTURE, 3):
        raise ValueError(f"scene {token}: candidates must be shaped (K, {NUM_FUTURE}, 3), got {cand.shape}")
    if reference is not None:
        reference = np.asarray(reference, dtype=np.float64)
        if reference.shape != (NUM_FUTURE, 3) or not np.isfinite(reference).all():
            raise ValueError(
                f"scene {token}: reference must be a finite ({NUM_FUTURE}, 3) array, got {reference.shape}"
            )
    if previous_states is not None and np.shape(previous_states) != (len(cand), 41, 11):
        raise ValueError(
            f"scene {token}: previous_states must be ({len(cand)}, 41, 11), got {np.shape(previous_states)}"
        )
    ctx = scene_context(scene, config, cache_dir)
    finite, absurd, ref_poses, fit_inputs = fused.checked_prepare(cand, ctx.start, MAX_ABS_COORD)
    valid, errors = _row_errors(finite, absurd)
    k = len(cand)
    all_valid = len(errors) == 0
    good = np.arange(k) if all_valid else np.flatnonzero(valid)
    if len(good) and not all_valid:  # prepare the valid rows alone (the velocity fit's BLAS call is per shape)
        ref_poses, fit_inputs = ref_poses[good], [np.ascontiguousarray(a[good]) for a in fit_inputs]
    cols = np.zeros((len(SCORE_COLUMNS), k))
    if len(good):
        refs = _reference_vectors(scene, ctx, config, reference)
        if previous_states is None:
            _, _, scored = fused.score_prepared(ctx, ref_poses, fit_inputs, config, refs,
                                                config.human_penalty_filter)
        else:
            states, raw = fused.rollout_raw(ctx, ref_poses, fit_inputs, config)
            ec = extended_comfort(states, np.asarray(previous_states, dtype=np.float64)[good], previous_dt, config)
            scored = fused.columns(raw, ec, refs[0], refs[1], refs[2] if config.human_penalty_filter else None, config)
        if all_valid:
            cols = scored
        else:
            cols[:, good] = scored
    if previous_states is None:
        cols[_EC_ROW] = np.nan
    data = dict(zip(SCORE_COLUMNS, cols))
    data["valid"] = valid
    data["error"] = np.full(k, "", dtype=object) if all_valid else np.array(errors, dtype=object)
    data["ep_reference"] = np.full(k, "pdm_closed" if reference is None else "given", dtype=object)
    return data


def _reference_vectors(scene: Scene | str, ctx: SceneContext, config: ScorerConfig,
                       reference: np.ndarray | None) -> np.ndarray:
    """(3, RAW + 1) :func:`fused.raw_vector` of the HEAD EP reference, the v1.1 one and the human (a copy of the
    HEAD reference's when the penalty filter is off): cached per (token, config) for PDM-Closed references."""
    if reference is not None:
        given = fused.raw_vector(_given_reference(ctx, config, reference))
        human = fused.raw_vector(_baselines(scene, ctx, config, False)["human"]) if config.human_penalty_filter else given
        vectors = np.stack([given, given, human])
        vectors.flags.writeable = False  # read-only like the cached ones: one specialisation of the fused kernel
        return vectors

    def make() -> np.ndarray:
        base = _baselines(scene, ctx, config, need_pdm_closed=True)
        head, v1 = fused.raw_vector(base["pdm_closed"]), fused.raw_vector(base["pdm_closed_v1"])
        vectors = np.stack([head, v1, fused.raw_vector(base["human"]) if config.human_penalty_filter else head])
        vectors.flags.writeable = False
        return vectors

    return _VECTORS.get_or((ctx.token, config), config.pdm_cache_size, make)


def score_human(scene: Scene, config: ScorerConfig | None = None) -> pd.DataFrame:
    """One-row DataFrame: the logged GT (``scene.ego.future_poses``) scored like a candidate."""
    return score_trajectories(scene, np.asarray(scene.ego.future_poses)[None], None, config)
