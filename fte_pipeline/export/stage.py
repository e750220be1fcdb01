"""The ``export`` stage (reduce): SFT (LLaMA-Factory), RL (EasyR1, optional verl), stats and dataset card.

Inputs: ``ingest`` scene shards (images, ego history, command, source, license), ``cot`` shards (one row per
exported sample: ``token``, ``candidate_id``, ``kind``, ``poses``, ``answer``) and ``stats`` (``stats.json``).
Writes under ``runs/<run>/export/``::

    README.md  dataset_info.json  stats.json  stats_provenance.json  reward.py  rescore.json
    sft/train-0000j-of-0000M.parquet          (one shard per non-empty cot shard)
    rl/data/train-0000j-of-0000M.parquet      (one shard per cot shard with train tokens)
    rl/data/test-00000-of-00001.parquet       (if the test split is not empty)
    rl/verl/{train,test}-*.parquet            (with verl: true)

Empty shards are never written (``datasets`` cannot read a Parquet file without rows). The whole export is
built in ``runs/<run>/.export.staging/`` and swapped in for the old one in one step
(:func:`fte_pipeline.runner.atomic.replace_dir`): a run killed at any point leaves the previous export whole,
never a mix of old and new shards.
Every answer's ``future_trajectory`` is re-rendered from the sample's poses with ``stats.json``, then re-scored
as the RL reward reads it (rounded, de-normalized; :mod:`fte_pipeline.export.answer_check`): an expansion whose
answer does not pass ``rescore_min`` is dropped and listed in ``rescore.json``. Each scene's image follows
``image_policy``; the view is recorded per row. Every RL row carries the stats fingerprint, which the shipped
``reward.py`` checks against the statistics it de-normalizes with. Rows are
ordered by (token, candidate_id); same inputs and config give byte-identical files, and a rerun replaces the
folder (no stale shard of an earlier plan survives), so no row is ever duplicated.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from fte_pipeline.export.answer_check import RESCORE_METRICS, answer_scores
from fte_pipeline.export.dataset_card import CardFacts, render_card
from fte_pipeline.filter.bev_view import bev_png
from fte_pipeline.export.hf import image_cell, shard_name
from fte_pipeline.cot.prompt import scene_user_prompt, user_prompt
from fte_pipeline.export.rl import easyr1_record, easyr1_table, verl_record, verl_table
from fte_pipeline.export.sft import dataset_info_entry, render_answer, sft_record, sft_table
from fte_pipeline.export.reward_file import REWARD_FILE, reward_module_source
from fte_pipeline.export.stats_stage import PROVENANCE_FILE, STATS_FILE
from fte_pipeline.scene.trajectory_text import TrajectoryStats
from fte_pipeline.runner.atomic import atomic_write_bytes, atomic_write_json, atomic_write_parquet, atomic_write_text, replace_dir
from fte_pipeline.runner.lock import LOCK_NAME
from fte_pipeline.runner.manifest import MANIFEST_NAME, load_manifest
from fte_pipeline.runner.registry import STAGES
from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage
from fte_pipeline.scene.codec import arrow_to_poses
from fte_pipeline.sources.intent_route import intent_routes, route_label, scene_with_route, scoring_route
from fte_pipeline.sources.licenses import dataset_license
from fte_pipeline.scene.datatypes import COMMANDS, Scene
from fte_pipeline.scene.io import read_scene_tokens, read_scenes
from fte_pipeline.scoring.context import ScoringInputError

SFT_DIR = "sft"
RL_DIR = "rl/data"
VERL_DIR = "rl/verl"
HUMAN_KIND = "human"
POLICY_SKIP = "image policy"
RESCORE_FILE = "rescore.json"
IMAGE_POLICIES = ("auto", "camera", "bev", "any")
INTER_KIND = "inter"  # inter-intent samples: the prompt carries the intent they were scored under


@dataclass
class ExportConfig:
    test_fraction: float = field(
        default=0.05, metadata={"help": "share of scene tokens in the RL test split (the smallest sha256(token) first)"}
    )
    test_tokens_file: str = field(
        default="", metadata={"help": "file with one RL test token per line; overrides test_fraction when set"}
    )
    verl: bool = field(default=False, metadata={"help": "also write the verl variant under rl/verl/"})
    image_policy: str = field(
        default="auto",
        metadata={"help": "image of each record: camera (front camera only; scenes without one are skipped), bev (the "
                  "BEV raster for every scene), any (camera, else BEV), auto (camera for logs recorded with a front "
                  "camera, e.g. NAVSIM or nuScenes with sensor blobs; any for the others)"},
    )
    image_path_prefix: str = field(
        default="", metadata={"help": "prefix of the provenance path stored beside each embedded image, e.g. navsim/"}
    )
    dataset_name: str = field(default="fte_sft", metadata={"help": "LLaMA-Factory dataset name in dataset_info.json"})
    data_source: str = field(default="fte_navsim", metadata={"help": "verl data_source of every RL row"})

    rescore_metric: str = field(
        default="released_pdms",
        metadata={"help": "re-score each answer's rounded, de-normalized trajectory with: released_pdms (the released "
                  "reward server's pdms), sdr (its pdms_scaled), pdms (v1.1), epdms, or none (no check)"},
    )
    rescore_min: float = field(
        default=0.95, metadata={"help": "keep an expansion only if its answer's re-score is > this (0-1 scale)"}
    )

    def __post_init__(self) -> None:
        if not 0.0 <= self.test_fraction < 1.0:
            raise ValueError(f"export.test_fraction must be in [0, 1), got {self.test_fraction}")
        if self.image_policy not in IMAGE_POLICIES:
            raise ValueError(f"export.image_policy must be one of {IMAGE_POLICIES}, got {self.image_policy!r}")
        if self.rescore_metric not in RESCORE_METRICS:
            raise ValueError(f"export.rescore_metric must be one of {RESCORE_METRICS}, got {self.rescore_metric!r}")


@dataclass
class _SceneFacts:
    """What the export needs of one scene."""

    image: dict
    view: str
    prompt: str
    gt: np.ndarray
    source: str
    license: str
    scene: Scene

    def prompt_for(self, intent: str) -> str:
        """The user prompt with ``intent`` as the command (an inter-intent sample's), else the scene's own."""
        if intent == self.scene.ego.command_name or intent not in COMMANDS:
            return self.prompt
        return user_prompt(self.scene.ego.history_poses, np.eye(len(COMMANDS), dtype=np.int8)[COMMANDS.index(intent)])


def camera_logs(ingest_paths) -> set[tuple[str, str]]:
    """(source, log_id) of every log with at least one scene carrying a front-camera JPEG (columns only, no
    scene decoding)."""
    logs = set()
    for path in ingest_paths:
        table = pq.read_table(path, columns=["source", "log_id", "camera.jpeg"])
        has = pc.fill_null(pc.greater(pc.binary_length(table.column("camera.jpeg")), 0), False).to_numpy(zero_copy_only=False)
        for source, log_id, ok in zip(table.column("source").to_pylist(), table.column("log_id").to_pylist(), has):
            if ok:
                logs.add((source, log_id))
    return logs


def image_view(scene: Scene, policy: str, logs_with_camera: set[tuple[str, str]]) -> str | None:
    """The view ``image_policy`` gives ``scene``: "camera", "bev", or None (skipped: no camera under ``camera``)."""
    if policy == "auto":
        policy = "camera" if (scene.source, scene.log_id) in logs_with_camera else "any"
    if policy == "bev":
        return "bev"
    if scene.camera is not None and scene.camera.jpeg:
        return "camera"
    return "bev" if policy == "any" else None


def scene_image(scene: Scene, view: str, config: ExportConfig) -> dict:
    """The scene's HF Image cell for ``view``: the front camera JPEG, or the filter stage's BEV raster of the
    scene at t0 (no future)."""
    base = f"{config.image_path_prefix}{scene.source}/{scene.log_id}"
    if view == "camera":
        return image_cell(scene.camera.jpeg, f"{base}/{scene.camera.name}/{scene.token}.jpg")
    return image_cell(bev_png(scene), f"{base}/BEV/{scene.token}.png")


def choose_test_tokens(tokens: list[str], config: ExportConfig) -> set[str]:
    """The RL test split: the tokens listed in ``test_tokens_file``, else the ``ceil(fraction * n)`` tokens with the
    smallest sha256 (deterministic, independent of shard layout)."""
    if config.test_tokens_file:
        path = Path(config.test_tokens_file)
        if not path.exists():
            raise FileNotFoundError(f"export.test_tokens_file: {path} does not exist")
        wanted = {line.split("\t")[0].strip() for line in path.read_text().splitlines() if line.strip()}
        return wanted & set(tokens)
    n = int(np.ceil(config.test_fraction * len(tokens)))
    return set(sorted(set(tokens), key=lambda t: hashlib.sha256(t.encode()).hexdigest())[:n])


def _stage_counts(run_dir: Path) -> tuple[dict[str, dict], dict[str, int]]:
    """Per-stage counts from the run's manifests and the select drop-reason totals."""
    counts, reasons = {}, defaultdict(int)
    for name in STAGES:
        if name == "export":
            continue
        manifest = load_manifest(run_dir / name)
        if manifest is None:
            continue
        counts[name] = {
            "status": manifest.get("status", "?"),
            "rows": manifest.get("num_rows", 0),
            "skipped_items": manifest.get("num_failures", 0),
        }
        if name == "select":
            for shard in manifest.get("shards", {}).values():
                for reason, n in shard.get("stats", {}).get("drop_reasons", {}).items():
                    reasons[reason] += n
    return counts, dict(sorted(reasons.items()))


def _stats_provenance(task: ShardTask, stats: TrajectoryStats) -> dict:
    """The stats stage's ``stats_provenance.json`` (its fingerprint must match ``stats.json``), or, for a stats
    folder written without one, a record holding the fingerprint and point count only."""
    paths = [Path(p) for p in task.input_paths("stats") if Path(p).name == PROVENANCE_FILE]
    if not paths:
        return {"fingerprint": stats.fingerprint(), "source": "unknown", "origin": "unknown (no stats_provenance.json)",
                "num_points": stats.num_points}
    provenance = json.loads(paths[0].read_text())
    if provenance.get("fingerprint") != stats.fingerprint():
        raise ValueError(f"{paths[0]}: fingerprint {provenance.get('fingerprint')} does not match {STATS_FILE} "
                         f"({stats.fingerprint()}); re-run the stats stage")
    return provenance


class _SplitWriter:
    """Writes the non-empty shards of one split, then names them ``{split}-{j:05d}-of-{M:05d}.parquet``.

    Shards are staged under ``<export>/.staging/`` while the task runs (an empty Parquet file breaks
    ``datasets``, so empty shards are not written and the final count M is known only at the end).
    """

    def __init__(self, out: Path, folder: str, split: str) -> None:
        self.staging = out / ".staging" / folder.replace("/", "_")
        self.folder = out / folder
        self.split = split
        self.staged: list[Path] = []

    def add(self, table: pa.Table) -> None:
        if table.num_rows:
            self.staged.append(atomic_write_parquet(self.staging / f"{self.split}-{len(self.staged):05d}.parquet", table))

    def finish(self) -> set[str]:
        """Moves the staged shards into place; returns their final names."""
        names = [shard_name(self.split, j, len(self.staged)) for j in range(len(self.staged))]
        self.folder.mkdir(parents=True, exist_ok=True)
        for path, name in zip(self.staged, names):
            path.replace(self.folder / name)
        return set(names)


class ExportStage(Stage):
    name = "export"
    config_cls = ExportConfig
    inputs = ("ingest", "cot", "stats")
    kind = "reduce"
    description = "SFT (LLaMA-Factory) and RL (EasyR1/verl) Parquet shards"

    def plan(self, config: ExportConfig, ctx: RunContext) -> list[ShardTask]:
        """The one reduce task; a test token file is listed as an input so editing it re-runs the export."""
        tasks = super().plan(config, ctx)
        if config.test_tokens_file:
            for task in tasks:
                task.inputs["test_tokens"] = [Path(config.test_tokens_file)]
        return tasks

    def run_shard(self, task: ShardTask, config: ExportConfig, ctx: RunContext) -> ShardResult:
        out = ctx.run_dir / f".{self.name}.staging"  # the whole export is built here, then swapped in
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        stats_path = next(p for p in task.input_paths("stats") if Path(p).name == STATS_FILE)
        stats = TrajectoryStats.load(stats_path)
        provenance = _stats_provenance(task, stats)
        fingerprint = provenance["fingerprint"]
        cot_paths = task.input_paths("cot")
        scene_shard: dict[str, Path] = {}
        for path in task.input_paths("ingest"):
            for token in read_scene_tokens(path):
                scene_shard.setdefault(token, Path(path))
        logs_with_camera = camera_logs(task.input_paths("ingest"))
        all_tokens = [t for p in cot_paths for t in pq.read_table(p, columns=["token"]).column("token").to_pylist()]
        test_tokens = choose_test_tokens(sorted(set(all_tokens)), config)

        failures: list[Failure] = []
        sft_counts = {"human": 0, "expansion": 0}
        views = {"camera": 0, "bev": 0}
        row_views = {"camera": 0, "bev": 0}
        sources: dict[str, dict] = {}
        rescore = {"metric": config.rescore_metric, "min": config.rescore_min, "checked_human": 0,
                   "checked_expansions": 0, "human_at_or_below": 0, "dropped": []}
        rl_train_counts, rl_test = 0, []
        writers = [_SplitWriter(out, SFT_DIR, "train"), _SplitWriter(out, RL_DIR, "train"), _SplitWriter(out, RL_DIR, "test")]
        if config.verl:
            writers += [_SplitWriter(out, VERL_DIR, "train"), _SplitWriter(out, VERL_DIR, "test")]
        sft_w, rl_w, rl_test_w = writers[:3]
        for cot_path in ctx.progress(cot_paths, desc="export", unit="shard"):
            cot = pq.read_table(cot_path)
            facts = self._scene_facts(cot.column("token").to_pylist(), scene_shard, config, logs_with_camera,
                                      str(cot_path), failures)
            for f in facts.values():
                views[f.view] += 1
                entry = sources.setdefault(f.source, {"scenes": 0, **asdict(dataset_license(f.source, str(cot_path), "source"))})
                entry["scenes"] += 1
            records = self._sft_records(cot, facts, stats, str(cot_path), failures)
            inter = {c: str(i) for c, k, i in zip(cot.column("candidate_id").to_pylist(), cot.column("kind").to_pylist(),
                     cot.column("intent").to_pylist() if "intent" in cot.column_names else [""] * cot.num_rows) if k == INTER_KIND}
            records = self._rescore(records, facts, stats, config, str(cot_path), failures, rescore, inter)
            for r in records:
                sft_counts["human" if r["kind"] == HUMAN_KIND else "expansion"] += 1
                row_views[r["view"]] += 1
            sft_w.add(sft_table(records))
            rows = {t: easyr1_record(t, f.image, f.prompt, f.gt, f.view, fingerprint) for t, f in sorted(facts.items())}
            train = [r for t, r in rows.items() if t not in test_tokens]
            rl_test += [r for t, r in rows.items() if t in test_tokens]
            rl_w.add(easyr1_table(train))
            if config.verl:
                writers[3].add(verl_table([verl_record(r, "train", j, config.data_source) for j, r in enumerate(train, rl_train_counts)]))
            rl_train_counts += len(train)
        rl_test.sort(key=lambda r: r["answer"]["token"])
        rl_test_w.add(easyr1_table(rl_test))
        if config.verl:
            writers[4].add(verl_table([verl_record(r, "test", j, config.data_source) for j, r in enumerate(rl_test)]))
        finished = [w.finish() for w in writers]  # a fresh folder: no stale shard of an earlier plan
        verl_files = {"train": sorted(finished[3]), "test": sorted(finished[4])} if config.verl else {}
        shutil.rmtree(out / ".staging", ignore_errors=True)

        atomic_write_bytes(out / STATS_FILE, Path(stats_path).read_bytes())
        atomic_write_json(out / PROVENANCE_FILE, provenance)
        atomic_write_text(out / REWARD_FILE, reward_module_source(fingerprint))
        atomic_write_json(out / RESCORE_FILE, rescore)
        atomic_write_json(out / "dataset_info.json", {config.dataset_name: dataset_info_entry(SFT_DIR)})
        counts, reasons = _stage_counts(ctx.run_dir)
        policy_skips = sum(1 for f in failures if f.field == "camera" and f.error.startswith(POLICY_SKIP))
        card = CardFacts(
            run=ctx.run_dir.name,
            sources=dict(sorted(sources.items())),
            stage_counts=counts,
            drop_reasons=reasons,
            sft_rows=sft_counts,
            rl_rows={"train": rl_train_counts, "test": len(rl_test)},
            views=views,
            row_views=row_views,
            image_policy=config.image_policy,
            policy_skips=policy_skips,
            stats=stats,
            stats_provenance=provenance,
            rescore={k: v for k, v in rescore.items() if k != "dropped"} | {"dropped": len(rescore["dropped"])},
            verl=config.verl,
            verl_files=verl_files,
            dataset_name=config.dataset_name,
            failures=len(failures),
        )
        atomic_write_text(out / "README.md", render_card(card))
        replace_dir(out, ctx.stage_dir, carry=(MANIFEST_NAME, LOCK_NAME))
        artifacts = ["README.md", "dataset_info.json", STATS_FILE, PROVENANCE_FILE, REWARD_FILE, RESCORE_FILE, "sft", "rl"]
        summary = {
            "rows": sft_counts["human"] + sft_counts["expansion"],
            "sft": sft_counts,
            "rl": {"train": rl_train_counts, "test": len(rl_test)},
            "views": views,
            "licenses": {name: {k: v for k, v in entry.items() if k != "hub_id"} for name, entry in sorted(sources.items())},
            "stats_fingerprint": fingerprint,
            "rescore_dropped": len(rescore["dropped"]),
        }
        return ShardResult(failures=failures, artifacts=artifacts, stats=summary)

    @staticmethod
    def _scene_facts(
        tokens: list[str], scene_shard: dict[str, Path], config: ExportConfig, logs_with_camera: set[tuple[str, str]],
        source: str, failures: list[Failure],
    ) -> dict[str, _SceneFacts]:
        """Image, prompt and GT of every scene of ``tokens`` (missing / unusable scenes, and scenes the image policy
        rules out, become failures)."""
        wanted = sorted(set(tokens))
        by_shard: dict[Path, list[str]] = defaultdict(list)
        for token in wanted:
            if token in scene_shard:
                by_shard[scene_shard[token]].append(token)
            else:
                failures.append(Failure(source, "scene not found in the ingest shards", scene=token, field="token"))
        facts: dict[str, _SceneFacts] = {}
        for path, shard_tokens in sorted(by_shard.items()):
            for scene in read_scenes(path, shard_tokens):
                view = image_view(scene, config.image_policy, logs_with_camera)
                if view is None:
                    failures.append(Failure(str(path), f"{POLICY_SKIP}: no front camera image under image_policy "
                                            f"{config.image_policy!r}", scene=scene.token, field="camera"))
                    continue
                try:
                    prompt = scene_user_prompt(scene)
                except ValueError as exc:
                    failures.append(Failure(str(path), str(exc), scene=scene.token, field="ego.history_poses"))
                    continue
                image = scene_image(scene, view, config)
                facts[scene.token] = _SceneFacts(image, view, prompt, scene.ego.future_poses, scene.source, scene.license, scene)
        return facts

    @staticmethod
    def _sft_records(
        cot: pa.Table, facts: dict[str, _SceneFacts], stats: TrajectoryStats, source: str, failures: list[Failure]
    ) -> list[dict]:
        """SFT records of one cot shard, ordered by (token, candidate_id); bad samples become failures."""
        tokens = cot.column("token").to_pylist()
        ids = cot.column("candidate_id").to_pylist()
        kinds = cot.column("kind").to_pylist()
        intents = cot.column("intent").to_pylist() if "intent" in cot.column_names else [""] * len(kinds)
        answers = cot.column("answer").to_pylist()
        poses = arrow_to_poses(cot.column("poses"))
        records, seen = [], set()
        for i in sorted(range(len(tokens)), key=lambda j: (tokens[j], ids[j])):
            token = tokens[i]
            if token not in facts:
                continue  # already recorded as a scene failure
            if ids[i] in seen:
                failures.append(Failure(source, f"duplicate sample {ids[i]!r}", scene=token, field="candidate_id"))
                continue
            seen.add(ids[i])
            try:
                answer = render_answer(answers[i] or "", poses[i], stats)
            except ValueError as exc:
                failures.append(Failure(source, f"sample {ids[i]!r}: {exc}", scene=token, field="answer"))
                continue
            f = facts[token]
            prompt = f.prompt_for(str(intents[i])) if kinds[i] == INTER_KIND else f.prompt
            records.append(sft_record(token, ids[i], kinds[i], f.image, prompt, answer, f.view))
        return records

    @staticmethod
    def _rescore(
        records: list[dict], facts: dict[str, _SceneFacts], stats: TrajectoryStats, config: ExportConfig,
        source: str, failures: list[Failure], report: dict, inter_intents: dict[str, str] | None = None,
    ) -> list[dict]:
        """The records whose answer, as the reward reads it, passes ``rescore_min`` (human GT rows always stay).

        Scores every answer's parsed, de-normalized trajectory with ``rescore_metric`` (one scorer call per scene
        and route: an inter-intent sample, ``inter_intents`` candidate_id -> intent, under its intent's route as the
        score stage did);
        adds the counts and every dropped expansion to ``report``.
        """
        if config.rescore_metric == "none":
            return records
        inter_intents = inter_intents or {}
        by_token: dict[str, list[dict]] = defaultdict(list)
        for r in records:
            by_token[r["id"]].append(r)
        kept = []
        for token, rows in by_token.items():
            scene = facts[token].scene
            routes = intent_routes(scene) if any(r["candidate_id"] in inter_intents for r in rows) else {}
            target = [scoring_route(scene, r["kind"], inter_intents.get(r["candidate_id"], ""), routes) for r in rows]
            scores = np.full(len(rows), -np.inf)
            for key in dict.fromkeys(route_label(t) for t in target):  # the scene's route, then each intent route
                part = [j for j, t in enumerate(target) if route_label(t) == key]
                routed = target[part[0]]
                try:
                    scores[part] = answer_scores(scene if routed is None else scene_with_route(scene, routed),
                                                 [rows[j]["conversations"][1]["value"] for j in part], stats, config.rescore_metric)
                except ScoringInputError as exc:
                    failures.append(Failure(source, f"answers cannot be re-scored: {exc}", scene=token, field="answer"))
            for r, score in zip(rows, scores):
                human = r["kind"] == HUMAN_KIND
                report["checked_human" if human else "checked_expansions"] += 1
                if score > config.rescore_min:
                    kept.append(r)
                elif human:
                    report["human_at_or_below"] += 1
                    kept.append(r)
                else:
                    report["dropped"].append({"candidate_id": r["candidate_id"], "score": round(float(score), 6)})
        return kept
