"""The ``score`` stage: PDMS v1.1, EPDMS v2 and SDR for every expanded candidate and each scene's human GT.

Inputs: shard ``i`` of ``ingest`` (scenes) and of ``expand`` (candidates, docs/architecture.md). For each
scene the logged GT future (row 0) and all of the scene's candidates are scored in ONE vectorized call of
:func:`fte_pipeline.scoring.api.score_columns` plus SDR (:func:`~fte_pipeline.scoring.reward.spanning_driving_reward`),
assembled as Arrow columns (no DataFrame per scene). Output
``scores-0000i-of-0000N.parquet``, rows in scene-shard order, per scene the human row first, then its
candidates in expand order:

* the expand columns ``token, candidate_id, intent, kind, noise_scale, sample_index, seed, poses``; the human
  row has ``candidate_id = "{token}:human"``, ``kind = "human"``, ``intent`` = the scene command,
  ``noise_scale = 0``, ``sample_index = -1``, ``seed = -1``;
* ``nc, dac, ddc, tlc, ep, ttc, c, hc, lk, ec`` (NaN where not computable), ``pdms``, ``epdms``, the
  unfiltered v1.1 sub-scores PDMS is built from (``nc_v1, dac_v1, ddc_v1, ep_v1, ttc_v1, c_v1``) and ``sdr``;
* ``ep_reference``: what EP was normalised against ("pdm_closed" here: the scorer's PDM-Closed reference);
* ``route``: the route the row was scored under: "scene" (the scene's own) or, for an inter-intent candidate
  of left / straight / right, the space-joined lane ids of that intent's route
  (:mod:`fte_pipeline.sources.intent_route`; PDM-Closed on it is the EP reference, its lanes DDC's);
* ``valid`` (bool) and ``error`` ("" when valid): a bad trajectory (NaN / inf / coordinates beyond the
  scorer's bound) keeps its row with the scorer's documented zero scores (SDR 0) and is also reported as a
  ``Failure``.

The manifest summary's ``human_dac_per_source`` gives, per source dataset and drivable-area provenance
(:mod:`fte_pipeline.scene.provenance`), the fraction of scenes whose logged GT passes DAC (unfiltered
``dac_v1``); below 1 it points at map defects rather than bad driving. The summary's means come from each
shard's exact metric sums (its stats' ``metric_sums``), so ``finalize`` reads no shard back.

With ``scene_cache`` (default), each scored scene's scorer structures (map indices, observations, both
PDM-Closed references, baseline metrics) are also written to ``cache/<hash of token>.scene``
(:mod:`fte_pipeline.scoring.scene_cache`; skipped when a current entry exists, rebuilt when stale; written
by one background thread, so the writes overlap the scoring of the next scenes), so
``fte serve-scorer --run`` answers at full speed from its first request.

A scene the scorer rejects (no drivable area / route: ``ScoringInputError``) or that fails otherwise gets no
rows and one ``Failure``; candidates whose token is not in the scene shard are reported the same way.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage
from fte_pipeline.scene.codec import arrow_to_poses, poses_to_arrow
from fte_pipeline.scene.datatypes import Scene
from fte_pipeline.scene.io import read_scene_tokens, read_scenes
from fte_pipeline.scene.provenance import drivable_provenance
from fte_pipeline.scene.candidates import CANDIDATE_COLUMNS, CANDIDATE_SCHEMA, with_defaults
from fte_pipeline.geometry.intent import GEOMETRIC_INTENTS
from fte_pipeline.scoring import scene_cache
from fte_pipeline.scoring.api import scene_entry, score_columns
from fte_pipeline.scoring.reward import SDR_VARIANTS, spanning_driving_reward
from fte_pipeline.sources.intent_route import SCENE_ROUTE, intent_routes, route_label, scene_with_route, scoring_route

METRIC_COLUMNS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "c", "hc", "lk", "ec", "pdms", "epdms",
                  "nc_v1", "dac_v1", "ddc_v1", "ep_v1", "ttc_v1", "c_v1", "sdr")
HUMAN_KIND = "human"
#: The candidate columns carried into the scores (all but ``poses``) and their schema.
ID_COLUMNS = CANDIDATE_COLUMNS[:-1]
ID_SCHEMA = pa.schema([CANDIDATE_SCHEMA.field(name) for name in ID_COLUMNS])
#: Sub-folder of the stage folder holding the persistent per-scene scorer cache (``scene_cache.cache_path``).
CACHE_FOLDER = "cache"

SCORES_SCHEMA = pa.schema(
    list(CANDIDATE_SCHEMA)
    + [(name, pa.float64()) for name in METRIC_COLUMNS]
    + [("ep_reference", pa.string()), ("route", pa.string()), ("valid", pa.bool_()), ("error", pa.string())]
)


@dataclass
class ScoreConfig:
    """Options of the ``score`` stage (defaults equal ``stages/score.yaml``)."""

    sdr_variant: str = field(
        default="pdms",
        metadata={"help": "SDR definition: 'pdms' (released server: gate NC, DAC; EP, TTC, HC) or 'epdms' (paper)"},
    )
    human_penalty_filter: bool = field(
        default=True, metadata={"help": "EPDMS human penalty filter of NAVSIM HEAD (ScorerConfig.human_penalty_filter)"}
    )
    scene_cache: bool = field(
        default=True,
        metadata={"help": "write each scored scene's scorer structures to score/cache/ (scoring.scene_cache), which "
                          "`fte serve-scorer --run` loads instead of rebuilding scenes"},
    )

    def __post_init__(self) -> None:
        if self.sdr_variant not in SDR_VARIANTS:
            raise ValueError(f"score.sdr_variant must be one of {sorted(SDR_VARIANTS)}, got {self.sdr_variant!r}")

    def scorer_config(self):
        from fte_pipeline.scoring.config import ScorerConfig

        return ScorerConfig(human_penalty_filter=self.human_penalty_filter)


def _human_columns(scene: Scene) -> dict[str, Any]:
    return {
        "token": scene.token,
        "candidate_id": f"{scene.token}:{HUMAN_KIND}",
        "intent": scene.ego.command_name,
        "kind": HUMAN_KIND,
        "noise_scale": 0.0,
        "sample_index": -1,
        "seed": -1,
        "round": -1,
        "parent": "",
    }


def score_scene(
    scene: Scene, candidates: pa.Table, candidate_poses: np.ndarray, config: ScoreConfig, scorer_config: Any
) -> pa.Table:
    """Scores one scene's human GT plus its (K, 8, 3) candidates (``candidates``: their K rows, with the
    ``ID_COLUMNS``); returns the K + 1 output rows (``SCORES_SCHEMA``).

    Inter-intent candidates of left / straight / right (other than the scene's command) are scored under
    their intent's route (:func:`~fte_pipeline.sources.intent_route.intent_routes`: its PDM-Closed is the EP
    reference, its lanes DDC's), one call per intent; everything else, and an intent without a route, in
    one call under the scene's route. ``route`` records which ("scene" or the intent route's lane ids).
    """
    poses = np.concatenate([scene.ego.future_poses[None].astype(np.float64), candidate_poses], axis=0)
    intents = np.array([scene.ego.command_name] + candidates.column("intent").to_pylist(), dtype=object)
    kinds = np.array([HUMAN_KIND] + candidates.column("kind").to_pylist(), dtype=object)
    routes = intent_routes(scene) if ((kinds == "inter") & np.isin(intents, GEOMETRIC_INTENTS)).any() else {}
    key = np.array([SCENE_ROUTE if scoring_route(scene, k, i, routes) is None else i for k, i in zip(kinds, intents)], dtype=object)
    n = len(poses)
    metrics = {name: np.empty(n) for name in METRIC_COLUMNS}
    text = {name: np.empty(n, dtype=object) for name in ("ep_reference", "route", "error")}
    valid = np.empty(n, dtype=bool)
    for k in [SCENE_ROUTE] + sorted(set(key) - {SCENE_ROUTE}):
        rows = np.flatnonzero(key == k)
        target = scene if k == SCENE_ROUTE else scene_with_route(scene, routes[k])
        part = score_columns(target, poses[rows], config=scorer_config)
        part["sdr"] = spanning_driving_reward(part, config.sdr_variant)
        for name in METRIC_COLUMNS:
            metrics[name][rows] = part[name]
        text["ep_reference"][rows] = part["ep_reference"]
        text["error"][rows] = part["error"]
        text["route"][rows] = SCENE_ROUTE if k == SCENE_ROUTE else route_label(routes[k])
        valid[rows] = part["valid"]
    ids = pa.concat_tables([pa.Table.from_pylist([_human_columns(scene)], schema=ID_SCHEMA),
                            candidates.select(list(ID_COLUMNS)).cast(ID_SCHEMA)])
    columns = {name: ids.column(name).combine_chunks() for name in ID_COLUMNS}
    columns["poses"] = poses_to_arrow(poses)
    columns |= {name: pa.array(metrics[name], type=pa.float64()) for name in METRIC_COLUMNS}
    columns |= {name: pa.array(text[name], type=pa.string()) for name in text}
    columns["valid"] = pa.array(valid, type=pa.bool_())
    return pa.Table.from_arrays([columns[f.name] for f in SCORES_SCHEMA], schema=SCORES_SCHEMA)


def _to_table(tables: list[pa.Table]) -> pa.Table:
    """One shard table from the per-scene tables of :func:`score_scene` (one chunk per column)."""
    return pa.concat_tables(tables).combine_chunks() if tables else SCORES_SCHEMA.empty_table()


class ScoreStage(Stage):
    name = "score"
    holds_model = True
    config_cls = ScoreConfig
    inputs = ("ingest", "expand")
    output_prefix = "scores"
    description = "PDMS v1.1 / EPDMS v2 / SDR for every candidate and the human GT"

    def run_shard(self, task: ShardTask, config: ScoreConfig, ctx: RunContext) -> ShardResult:
        scene_path, cand_path = task.input_path("ingest"), task.input_path("expand")
        candidates = with_defaults(pq.read_table(cand_path))
        missing = [c for c in CANDIDATE_COLUMNS if c not in candidates.column_names]
        if missing:
            raise KeyError(f"{cand_path}: candidates shard lacks columns {missing}")
        cand_poses = arrow_to_poses(candidates.column("poses"))
        cand_ids = candidates.select(list(ID_COLUMNS))
        by_token: dict[str, list[int]] = {}
        for i, token in enumerate(candidates.column("token").to_pylist()):
            by_token.setdefault(token, []).append(i)
        scorer_config = config.scorer_config()
        tokens = read_scene_tokens(scene_path)
        cache_dir = ctx.stage_dir / CACHE_FOLDER
        failures: list[Failure] = []
        tables: list[pa.Table] = []
        for token in sorted(set(by_token) - set(tokens)):
            failures.append(
                Failure(str(cand_path), f"{len(by_token[token])} candidates for a scene not in {scene_path}", scene=token, field="token")
            )
        counts = {"scenes": len(tokens), "scored_scenes": 0, "candidates": 0, "invalid_rows": 0}
        human_dac: dict[str, list[int]] = {}  # "source/drivable provenance" -> [scored scenes, human DAC passes]
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="scene-cache") as writer:  # fsyncs overlap scoring
            writes = []
            for scene in ctx.progress(read_scenes(scene_path), desc=f"score {task.index}", total=len(tokens), unit="scene"):
                rows = np.asarray(by_token.get(scene.token, []), dtype=np.int64)
                try:
                    out = score_scene(scene, cand_ids.take(rows), cand_poses[rows], config, scorer_config)
                except Exception as exc:  # ScoringInputError or a scorer bug: report the scene, score the rest
                    failures.append(Failure(str(scene_path), f"{type(exc).__name__}: {exc}", scene=scene.token, field="scene"))
                    continue
                valid = out.column("valid").to_numpy(zero_copy_only=False)
                if not valid.all():
                    bad = out.filter(pa.array(~valid))
                    for cid, error in zip(bad.column("candidate_id").to_pylist(), bad.column("error").to_pylist()):
                        failures.append(Failure(str(cand_path), error or "invalid trajectory", scene=scene.token, field=f"poses[{cid}]"))
                if config.scene_cache and not scene_cache.is_current(cache_dir, scene.token, scorer_config):
                    writes.append(writer.submit(scene_cache.save, cache_dir, *scene_entry(scene, scorer_config), scorer_config))
                counts["scored_scenes"] += 1
                dac_key = f"{scene.source}/{drivable_provenance(scene.map)}"
                scenes_dac = human_dac.setdefault(dac_key, [0, 0])
                scenes_dac[0] += 1
                scenes_dac[1] += int(out.column("dac_v1")[0].as_py() == 1.0)  # row 0: the human GT, unfiltered DAC
                counts["candidates"] += len(rows)
                counts["invalid_rows"] += int((~valid).sum())
                tables.append(out)
            for done in writes:  # a failed cache write fails the shard, as before
                done.result()
        table = _to_table(tables)
        stats = {"rows": table.num_rows, **counts, "human_dac": dict(sorted(human_dac.items())),
                 "metric_sums": metric_sums(table)}
        return ShardResult(table=table, failures=failures, stats=stats)

    def finalize(self, config: ScoreConfig, ctx: RunContext, manifest: dict[str, Any]) -> dict[str, Any]:
        """Summary: mean human PDMS / EPDMS / SDR and each sub-metric, candidate means, counts, from the done
        shards' ``metric_sums`` (a shard recorded without them is read back)."""
        done = {n: e for n, e in manifest["shards"].items() if e.get("status") == "done"}
        cols = ["kind", "valid", *METRIC_COLUMNS]
        sums = [e.get("stats", {}).get("metric_sums") or metric_sums(pq.read_table(ctx.stage_dir / n, columns=cols))
                for n, e in sorted(done.items())]

        def means(part: str) -> dict[str, float | None]:
            out = {}
            for m in METRIC_COLUMNS:
                total, count = math.fsum(s[part][m][0] for s in sums), sum(s[part][m][1] for s in sums)
                out[m] = round(total / count, 6) if count else None
            return out

        stats = [e.get("stats", {}) for e in manifest["shards"].values()]
        summary = {
            "human_mean": means(HUMAN_KIND),
            "candidate_mean": means("candidate"),
            "scenes": int(sum(s.get("scenes", 0) for s in stats)),
            "scored_scenes": int(sum(s[HUMAN_KIND]["rows"] for s in sums)),
            "candidates": int(sum(s["candidate"]["rows"] for s in sums)),
            "invalid_rows": int(sum(s["invalid_rows"] for s in sums)),
            "failures": int(manifest.get("num_failures", 0)),
            "sdr_variant": config.sdr_variant,
            "human_dac_per_source": human_dac_per_source(stats),
        }
        return {"summary": summary}


def metric_sums(table: pa.Table) -> dict[str, Any]:
    """Per part ("human" rows, "candidate" rows): ``rows`` and per metric [exact sum (``math.fsum``) of its
    non-NaN values, their count]; plus ``invalid_rows``: what ``finalize`` averages over the shards."""
    kind = table.column("kind").to_numpy(zero_copy_only=False)
    out: dict[str, Any] = {"invalid_rows": int((~table.column("valid").to_numpy(zero_copy_only=False)).sum())}
    for part, rows in ((HUMAN_KIND, kind == HUMAN_KIND), ("candidate", kind != HUMAN_KIND)):
        out[part] = {"rows": int(rows.sum())}
        for m in METRIC_COLUMNS:
            values = table.column(m).to_numpy()[rows]
            values = values[~np.isnan(values)]
            out[part][m] = [math.fsum(values.tolist()), int(len(values))]
    return out


def human_dac_per_source(shard_stats: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``{source: {drivable provenance: {scenes, human_dac}}}`` from the shards' ``human_dac`` counts.

    ``human_dac`` is the fraction of scored scenes whose logged GT passes DAC (unfiltered ``dac_v1``): below 1
    it shows map defects (e.g. cracks in a lane-union drivable area) rather than bad driving.
    """
    totals: dict[str, list[int]] = {}
    for stats in shard_stats:
        for key, (n, passed) in stats.get("human_dac", {}).items():
            total = totals.setdefault(key, [0, 0])
            total[0] += int(n)
            total[1] += int(passed)
    out: dict[str, dict[str, Any]] = {}
    for key, (n, passed) in sorted(totals.items()):
        source, _, provenance = key.partition("/")
        out.setdefault(source, {})[provenance] = {"scenes": n, "human_dac": round(passed / n, 6) if n else None}
    return out
