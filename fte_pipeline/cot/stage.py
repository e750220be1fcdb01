"""The ``cot`` stage: the four-stage chain of thought for every selected sample (human GT included).

Inputs: ``ingest`` shard ``i`` (the scenes) and ``select`` shard ``i`` (every scored row with ``selected``).
Output ``cot-0000i-of-0000N.parquet``, one row per selected row, in input order: ``token``, ``candidate_id``,
``kind``, ``intent``, ``poses`` (fixed_size_list<float64>[24]), ``answer`` (the strict JSON answer string),
``backend`` (``rules``, the VLM model name, or ``rules-fallback`` when the teacher failed), the four stages
as separate columns (``critical_objects`` JSON, ``explanation``, ``speed``, ``command``,
``future_trajectory``), ``attempts`` (teacher requests; 0 for rules) and ``teacher_errors``.

``future_trajectory`` is normalized with the released navtrain statistics; the export stage re-renders it
with the run's statistics.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fte_pipeline.cot.answer import AnswerError, dumps, validate_answer
from fte_pipeline.cot.explanation import sample_seed
from fte_pipeline.cot.rules import Derived, derive
from fte_pipeline.cot.teacher import Teacher, TeacherItem
from fte_pipeline.scene.trajectory_text import TrajectoryStats, navtrain_stats, trajectory_to_text
from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage
from fte_pipeline.scene.codec import arrow_to_poses, poses_to_arrow
from fte_pipeline.scene.datatypes import Scene
from fte_pipeline.scene.io import read_scenes

RULES = "rules"
FALLBACK = "rules-fallback"
REQUIRED_COLUMNS = ("token", "candidate_id", "kind", "intent", "poses", "selected")


@dataclass
class CotConfig:
    backend: str = field(default=RULES, metadata={"help": "'rules' (model-free, from the scene) or a VLM backend name: openai, transformers"})
    backend_options: dict = field(
        default_factory=dict, metadata={"help": "keyword options of the VLM backend (YAML mapping or a JSON object string), e.g. model, base_url"}
    )
    wording_seed: int = field(default=0, metadata={"help": "seed of the explanation wording (combined with each sample id) and of teacher sampling"})
    max_attempts: int = field(default=3, metadata={"help": "teacher requests per sample before it counts as failed"})
    max_tokens: int = field(default=1024, metadata={"help": "teacher answer length limit, tokens"})
    temperature: float = field(default=0.0, metadata={"help": "teacher sampling temperature (0 = greedy)"})
    fallback_to_rules: bool = field(default=True, metadata={"help": "after a failed teacher sample, write the rules answer (backend rules-fallback) instead of no row"})

    def options(self) -> dict[str, Any]:
        """``backend_options`` as a dict (a JSON string from the command line is decoded)."""
        if isinstance(self.backend_options, str):
            try:
                value = json.loads(self.backend_options or "{}")
            except json.JSONDecodeError as exc:
                raise ValueError(f"cot.backend_options: not a JSON object ({exc})") from exc
        else:
            value = self.backend_options
        if not isinstance(value, dict):
            raise ValueError(f"cot.backend_options: expected a mapping, got {type(value).__name__}")
        return dict(value)


OUTPUT_SCHEMA = pa.schema(
    [
        ("token", pa.string()),
        ("candidate_id", pa.string()),
        ("kind", pa.string()),
        ("intent", pa.string()),
        ("poses", pa.list_(pa.float64(), 24)),
        ("answer", pa.string()),
        ("backend", pa.string()),
        ("critical_objects", pa.string()),
        ("explanation", pa.string()),
        ("speed", pa.string()),
        ("command", pa.string()),
        ("future_trajectory", pa.string()),
        ("attempts", pa.int32()),
        ("teacher_errors", pa.list_(pa.string())),
    ]
)


def _row(base: dict[str, Any], answer: dict[str, Any], backend: str, attempts: int, errors: list[str]) -> dict[str, Any]:
    return {
        **base,
        "answer": dumps(answer),
        "backend": backend,
        "critical_objects": json.dumps(answer["critical_objects"]),
        "explanation": answer["explanation"],
        "speed": answer["meta_behaviour"]["speed"],
        "command": answer["meta_behaviour"]["command"],
        "future_trajectory": answer["future_trajectory"],
        "attempts": attempts,
        "teacher_errors": errors,
    }


def _table(rows: list[dict[str, Any]], poses: list[np.ndarray]) -> pa.Table:
    columns = {name: pa.array([r[name] for r in rows], type=OUTPUT_SCHEMA.field(name).type) for name in OUTPUT_SCHEMA.names if name != "poses"}
    columns["poses"] = poses_to_arrow(np.array(poses).reshape(-1, 8, 3))
    return pa.table({name: columns[name] for name in OUTPUT_SCHEMA.names}, schema=OUTPUT_SCHEMA)


class CotStage(Stage):
    name = "cot"
    holds_model = True
    config_cls = CotConfig
    inputs = ("ingest", "select")
    output_prefix = "cot"
    description = "four-stage chain of thought per selected sample"

    def run_shard(self, task: ShardTask, config: CotConfig, ctx: RunContext) -> ShardResult:
        select_path, scene_path = task.input_path("select"), task.input_path("ingest")
        source = str(select_path)
        table = pq.read_table(select_path)
        missing = [c for c in REQUIRED_COLUMNS if c not in table.column_names]
        if missing:
            raise KeyError(f"{source}: select table lacks columns {missing}")
        keep = np.flatnonzero(table.column("selected").to_numpy(zero_copy_only=False))
        table = table.take(keep)
        tokens = table.column("token").to_pylist()
        scenes = {s.token: s for s in read_scenes(scene_path, set(tokens))}
        poses_all = arrow_to_poses(table.column("poses"))
        stats = navtrain_stats()
        failures: list[Failure] = []
        work: list[tuple[dict[str, Any], np.ndarray, Derived]] = []
        for i, (token, cid, kind, intent) in enumerate(
            zip(tokens, table.column("candidate_id").to_pylist(), table.column("kind").to_pylist(), table.column("intent").to_pylist())
        ):
            scene = scenes.get(token)
            if scene is None:
                failures.append(Failure(str(scene_path), f"no scene for selected sample {cid!r}", scene=token, field="token"))
                continue
            poses = poses_all[i]
            try:
                derived = derive(scene, poses, str(intent), str(cid), stats, seed=config.wording_seed)
            except (ValueError, AnswerError) as exc:
                failures.append(Failure(source, f"sample {cid!r}: {exc}", scene=token, field="poses"))
                continue
            work.append(({"token": token, "candidate_id": cid, "kind": kind, "intent": intent}, poses, derived))
        if config.backend == RULES:
            rows = [_row(base, d.answer, RULES, 0, []) for base, _, d in work]
            kept_poses = [p for _, p, _ in work]
        else:
            rows, kept_poses = self._teach(work, scenes, config, failures, source, stats)
        result_stats = {"rows": len(rows), "selected": int(len(keep)), "backend": config.backend,
                        "fallbacks": sum(r["backend"] == FALLBACK for r in rows), "retried": sum(r["attempts"] > 1 for r in rows)}
        return ShardResult(table=_table(rows, kept_poses), failures=failures, stats=result_stats)

    def _teach(
        self,
        work: list[tuple[dict[str, Any], np.ndarray, Derived]],
        scenes: dict[str, Scene],
        config: CotConfig,
        failures: list[Failure],
        source: str,
        stats: TrajectoryStats,
    ) -> tuple[list[dict[str, Any]], list[np.ndarray]]:
        """Teacher answers for ``work`` (base row, poses, rules result); failures appended to ``failures``."""
        from fte_pipeline.vlm import base as vlm_base

        if not work:
            return [], []
        backend = vlm_base.shared_backend(config.backend, config.options())  # once per process (Ray actor), not per shard
        teacher = Teacher(backend, config.max_attempts, config.max_tokens, config.temperature)
        items = [
            TeacherItem(scenes[base["token"]], poses, str(base["intent"]), str(base["candidate_id"]), d.facts, d.meta,
                        seed=sample_seed(config.wording_seed, str(base["candidate_id"])) % 2**31)
            for base, poses, d in work
        ]
        results = teacher.label(items)
        rows, kept = [], []
        for (base, poses, derived), res in zip(work, results):
            answer = None
            if res.answer is not None:
                try:
                    answer = validate_answer({**res.answer, "future_trajectory": trajectory_to_text(poses, stats)})
                except AnswerError as exc:
                    res.errors.append(f"with the trajectory appended: {exc}")
                    res.answer = None
            if answer is None:
                failures.append(Failure(source, f"teacher failed on sample {base['candidate_id']!r} after {res.attempts} attempts: "
                                        + " | ".join(res.errors), scene=base["token"], field="answer"))
                if config.fallback_to_rules:
                    answer = derived.answer
            if answer is None:
                continue
            rows.append(_row(base, answer, res.model if res.answer is not None else FALLBACK, res.attempts, res.errors))
            kept.append(poses)
        return rows, kept
