"""verl and EasyR1 custom reward functions for exported FTE data (the released Curious-VLA text reward).

Each answer is parsed with the released reward parser (``future_trajectory``, first 8 tuples), de-normalized
with the **export's** ``stats.json`` and scored by scene token, in-process from a run's scene shards or through
a scoring server (``fte serve-scorer`` or the released one). The reward is SDR (the released ``pdms_scaled``);
the released raw ``pdms`` is returned beside it. An answer that does not parse, or whose token cannot be
scored, earns 0 without raising (as released).

Statistics are located by the ``stats_path`` argument, else ``$FTE_STATS_PATH``, else the default the caller
gives (the exported ``reward.py`` passes the ``stats.json`` beside it). Every exported RL row carries
``answer.stats_fingerprint``; a row whose fingerprint differs from the loaded statistics raises ValueError,
because de-normalizing with other statistics moves every trajectory (up to 23.5 m on the bundled sample).

Scoring backend: ``scenes`` (scene shard files or folders, ``os.pathsep``-separated in ``$FTE_SCENES``) for
in-process scoring, else the server at ``scorer_url`` / ``$FTE_SCORER_URL`` (default the released
``http://127.0.0.1:8901``).

* verl: ``compute_score(data_source, solution_str, ground_truth, extra_info=None, **kwargs) -> dict`` with
  ``score`` (SDR), ``pdms`` and ``parsed``; ``custom_reward_function.path=<export>/reward.py``.
* EasyR1 (batch): ``compute_score(reward_inputs: list[dict], **kwargs) -> list[dict]`` with ``overall``,
  ``format``, ``accuracy`` (SDR) and ``pdms``; ``worker.reward.reward_function=<export>/reward.py:compute_score_easyr1``.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pyarrow.parquet as pq

from fte_pipeline.scene.trajectory_text import TrajectoryStats
from fte_pipeline.scoring.reward import GroupScorer, http_group_scorer, local_group_scorer, text_rewards
from fte_pipeline.scoring.server import DEFAULT_PORT, SceneStore, scene_shards

ENV_STATS = "FTE_STATS_PATH"
ENV_SCENES = "FTE_SCENES"
ENV_SCORER_URL = "FTE_SCORER_URL"
DEFAULT_SCORER_URL = f"http://127.0.0.1:{DEFAULT_PORT}"
FINGERPRINT_KEY = "stats_fingerprint"


class _StoreMapping:
    """``token -> Scene`` over a :class:`SceneStore` (scenes decoded on demand, LRU-cached)."""

    def __init__(self, store: SceneStore):
        self._store = store

    def __contains__(self, token: object) -> bool:
        return token in self._store

    def __getitem__(self, token: str):
        return self._store.get(token)


@dataclass(frozen=True)
class RewardBackend:
    """The statistics a reward de-normalizes with, their fingerprint and the scorer."""

    stats: TrajectoryStats
    fingerprint: str
    stats_path: str
    score_group: GroupScorer

    def check(self, ground_truth: Any) -> None:
        """Raises ValueError if ``ground_truth`` carries a stats fingerprint other than this backend's."""
        expected = ground_truth.get(FINGERPRINT_KEY) if isinstance(ground_truth, Mapping) else None
        if expected and expected != self.fingerprint:
            raise ValueError(
                f"stats mismatch: the RL row was exported with statistics {expected}, but {self.stats_path} is "
                f"{self.fingerprint}; point {ENV_STATS} (or stats_path) at the export's stats.json"
            )


_BACKENDS: dict[tuple, RewardBackend] = {}
_LOCK = threading.Lock()


def reward_backend(
    stats_path: str | Path | None = None,
    scenes: str | Sequence[str | Path] | None = None,
    scorer_url: str | None = None,
    default_stats_path: str | Path | None = None,
    expected_fingerprint: str | None = None,
) -> RewardBackend:
    """The (cached) backend for these arguments / environment variables (see the module docstring); raises
    ValueError if the statistics' fingerprint is not ``expected_fingerprint`` (when given)."""
    stats_path = stats_path or os.environ.get(ENV_STATS) or default_stats_path
    if not stats_path:
        raise ValueError(f"no normalization statistics: pass stats_path or set {ENV_STATS} to the export's stats.json")
    scenes = scenes if scenes is not None else os.environ.get(ENV_SCENES) or None
    if isinstance(scenes, str):
        scenes = [p for p in scenes.split(os.pathsep) if p]
    scorer_url = scorer_url or os.environ.get(ENV_SCORER_URL) or DEFAULT_SCORER_URL
    key = (str(stats_path), tuple(map(str, scenes or ())), scorer_url)
    with _LOCK:
        if key not in _BACKENDS:
            stats = TrajectoryStats.load(stats_path)
            if scenes:
                scorer = local_group_scorer(_StoreMapping(SceneStore(scene_shards(scenes=scenes))))
            else:
                scorer = http_group_scorer(scorer_url)
            _BACKENDS[key] = RewardBackend(stats, stats.fingerprint(), str(stats_path), scorer)
        backend = _BACKENDS[key]
    backend.check({FINGERPRINT_KEY: expected_fingerprint})
    return backend


def easyr1_compute_score(reward_inputs: Sequence[Mapping[str, Any]], **backend_kwargs: Any) -> list[dict[str, float]]:
    """EasyR1 batch reward: one ``{"overall", "format", "accuracy", "pdms"}`` per ``{"response", "ground_truth"}``.

    ``ground_truth`` is the exported ``answer`` struct (``token``, ``gt``, ``stats_fingerprint``).
    """
    backend = reward_backend(**backend_kwargs)
    for sample in reward_inputs:
        backend.check(sample.get("ground_truth"))
    return text_rewards(reward_inputs, backend.score_group, backend.stats)


def verl_compute_score(
    data_source: str,
    solution_str: str,
    ground_truth: Any,
    extra_info: Any = None,
    stats_path: str | Path | None = None,
    scenes: str | Sequence[str | Path] | None = None,
    scorer_url: str | None = None,
    default_stats_path: str | Path | None = None,
    expected_fingerprint: str | None = None,
    **_verl_kwargs: Any,
) -> dict[str, float]:
    """verl reward for one response: ``{"score": SDR, "pdms": released raw PDMS, "parsed": 1.0 / 0.0}``.

    ``ground_truth`` is the exported ``reward_model.ground_truth`` (the EasyR1 answer struct); ``data_source``,
    ``extra_info`` and the keywords verl adds for reward-model routing (``reward_router_address``, ...) are
    accepted and not needed.
    """
    (reward,) = easyr1_compute_score(
        [{"response": solution_str, "ground_truth": ground_truth}], stats_path=stats_path, scenes=scenes,
        scorer_url=scorer_url, default_stats_path=default_stats_path, expected_fingerprint=expected_fingerprint,
    )
    return {"score": reward["overall"], "pdms": reward["pdms"], "parsed": reward["format"]}


def export_answers(export_dir: str | Path) -> tuple[list[dict], list[str]]:
    """Every SFT answer of an export as an EasyR1 reward input (``response`` + ``ground_truth`` with the export's
    fingerprint) and each one's ``kind``."""
    export_dir = Path(export_dir)
    provenance = json.loads((export_dir / "stats_provenance.json").read_text())
    inputs, kinds = [], []
    for path in sorted((export_dir / "sft").glob("*.parquet")):
        table = pq.read_table(path, columns=["id", "kind", "conversations"])
        for token, kind, turns in zip(*(table.column(c).to_pylist() for c in ("id", "kind", "conversations"))):
            gt = {"token": token, FINGERPRINT_KEY: provenance["fingerprint"]}
            inputs.append({"response": turns[-1]["value"], "ground_truth": gt})
            kinds.append(kind)
    return inputs, kinds


def main(argv: list[str] | None = None) -> int:
    """``python -m fte_pipeline.rl.reward_functions --export runs/demo/export --scenes runs/demo/ingest``: runs the
    export's own ``reward.py`` (verl and EasyR1 entry points) on every exported SFT answer; prints mean rewards."""
    import importlib.util

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--export", required=True, help="export folder (holds reward.py, stats.json, sft/)")
    parser.add_argument("--scenes", nargs="*", default=None, help="scene shard files / folders (in-process scoring)")
    parser.add_argument("--scorer-url", default=None, help=f"scoring server (default {DEFAULT_SCORER_URL})")
    args = parser.parse_args(argv)
    spec = importlib.util.spec_from_file_location("fte_export_reward", Path(args.export) / "reward.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    kwargs = {"scenes": args.scenes, "scorer_url": args.scorer_url}
    inputs, kinds = export_answers(args.export)
    easyr1 = module.compute_score_easyr1(inputs, **kwargs)
    verl = [module.compute_score("fte_navsim", s["response"], s["ground_truth"], None, **kwargs) for s in inputs]
    kinds_arr = np.array(kinds)
    for name, values in (("easyr1 overall", [r["overall"] for r in easyr1]), ("easyr1 pdms", [r["pdms"] for r in easyr1]),
                         ("verl score", [r["score"] for r in verl]), ("verl pdms", [r["pdms"] for r in verl])):
        v = np.array(values)
        print(f"{name:<16} all {v.mean():.4f} (n={len(v)})  human {v[kinds_arr == 'human'].mean():.4f}  "
              f"expansions {v[kinds_arr != 'human'].mean() if (kinds_arr != 'human').any() else float('nan'):.4f}  "
              f"min {v.min():.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
