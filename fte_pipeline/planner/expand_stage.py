"""``fte expand``: sample candidate trajectories per scene (Curious-VLA's exploratory data expansion).

* **intra-intent**: ``k`` samples per scene with the scene's own command;
* **inter-intent**: for challenging scenes (the ``filter`` stage's ``challenging`` column when that stage
  ran, plus the tokens of ``challenging_tokens_file``), ``k_inter`` samples for each intent of
  ``inter_intents`` other than the scene's own command (that one is already covered by intra, with the
  same seeds it would repeat those samples);
* for every noise scale of ``noise_scales``.

One output row per candidate (schema ``candidates`` in docs/architecture.md). Sample ``i`` of (token,
intent, noise scale) is drawn with seed :func:`~fte_pipeline.planner.interface.sample_seed` of (run seed,
token, intent, noise scale, i), recorded in the ``seed`` column. The planner is ours
(:class:`~fte_pipeline.planner.interface.DiffusionPlanner`, from the run's ``train-planner`` checkpoint
by default) or any ``module:Class`` implementing the planner interface.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from fte_pipeline.planner.interface import PRECISIONS, Planner, load_planner, sample_seeds
from fte_pipeline.planner.search import AnchorSettings, Group, GroupResult, SearchSettings, build_groups, candidate_id, search
from fte_pipeline.planner.train_stage import CHECKPOINT_NAME
from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage
from fte_pipeline.scene.candidates import CANDIDATE_SCHEMA
from fte_pipeline.scene.codec import poses_to_arrow
from fte_pipeline.scene.datatypes import COMMANDS, Scene
from fte_pipeline.scene.io import read_scenes
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.metrics.comfort import MAX_ABS_LAT_ACCEL

log = logging.getLogger("fte.expand")
SAMPLERS = ("search", "ddim")
#: the scorer configuration of the in-loop scores (the score stage's default: PDMS is the same either way).
SCORER_CONFIG = ScorerConfig(human_penalty_filter=True)


@dataclass
class ExpandConfig:
    planner: str = field(default="", metadata={"help": "'module:Class' of another planner (see planner/interface.py); empty: our diffusion planner"})
    checkpoint: str = field(default="", metadata={"help": f"planner checkpoint; empty: <run>/train-planner/{CHECKPOINT_NAME}"})
    k: int = field(default=32, metadata={"help": "intra-intent samples per scene (scene's own command)"})
    k_inter: int = field(default=32, metadata={"help": "inter-intent samples per alternative intent of a challenging scene"})
    noise_scales: list[float] = field(default_factory=lambda: [1.0, 1.5], metadata={"help": "noise-std multipliers; every scale is sampled"})
    num_steps: int = field(default=5, metadata={"help": "DDIM steps (leading spacing over T=100)"})
    eta: float = field(default=1.0, metadata={"help": "DDIM eta (1.0 as in ReCogDrive)"})
    noise_clip: float = field(default=1.0, metadata={"help": "clamp each injected standard normal draw to +-this before scaling (0: no clamp)"})
    min_std: float = field(default=1e-4, metadata={"help": "floor of the per-step noise std before the noise scale"})
    scale_initial_noise: bool = field(default=True, metadata={"help": "also scale the initial latent (noise_scale 0 then gives one deterministic sample)"})
    inter_intents: list[str] = field(default_factory=lambda: ["straight", "left", "right", "unknown"], metadata={"help": "intents tried in challenging scenes"})
    challenging_tokens_file: str = field(default="", metadata={"help": "text file of challenging scene tokens (one a line), used with or instead of the filter stage"})
    batch_groups: int = field(default=32, metadata={"help": "(scene, intent) groups per planner call"})
    precision: str = field(default="fp32", metadata={"help": "network precision of our planner: fp32, or bf16 (autocast; ~1.7x faster on CPUs with AVX512-BF16, poses differ by decimetres)"})
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0: torch's default; 1 is faster on a machine busy with other work)"})
    sampler: str = field(default="search", metadata={"help": "search (route-anchored truncated diffusion, scorer in the loop) or ddim (the paper's scaled-noise DDIM)"})
    search_round_sizes: list[int] = field(default_factory=lambda: [32, 32, 48, 48, 48, 48], metadata={"help": "search: samples per (scene, intent) in each round, truncated to the group's share of search_scene_budget"})
    search_noise_scales: list[float] = field(default_factory=lambda: [1.2, 1.2, 1.0, 1.0, 1.0, 1.0], metadata={"help": "search: noise scale of each round (non-increasing)"})
    search_start_steps: list[int] = field(default_factory=lambda: [4, 4, 4, 4, 4, 4], metadata={"help": "search: DDIM step index each round noises its anchors / parents to (of 5 steps: 2 t=40, 3 t=20, 4 t=0: one planner denoising step)"})
    search_scene_budget: int = field(default=256, metadata={"help": "search: most scorer calls per scene, split evenly over its (scene, intent) groups"})
    search_smooth_basis: int = field(default=3, metadata={"help": "search: re-noising noise as polynomials of degree 1..this in time (smooth, 0 at t0); 0: white per waypoint"})
    search_speed_range: list[float] = field(default_factory=lambda: [0.9, 1.3], metadata={"help": "search: rounds > 0 retime each parent along its path by a speed scale uniform in [lo, hi]"})
    search_perturb_lateral: float = field(default=1.5, metadata={"help": "search: rounds > 0 shift each parent sideways by up to +- this at 4 s, m"})
    search_project: bool = field(default=True, metadata={"help": "search: replace every denoised sample by the scorer's LQR tracker + bicycle rollout of it (kinematic projection)"})
    search_pass_bar: float = field(default=0.95, metadata={"help": "search: parents are samples with PDMS above this and >= the human's (the select bar); a group with none after a widening round stops"})
    search_smooth_residual: bool = field(default=True, metadata={"help": "search: keep only the smooth part (search_smooth_basis polynomials in time, 0 at t0) of the planner step's change to each anchor / parent"})
    search_perturb_shrink: float = field(default=0.8, metadata={"help": "search: round r > 0 perturbs with the speed and lateral ranges' distance from no change x this ** (r - 1) (shrinking scales)"})
    search_lateral_acc: float = field(default=2.5, metadata={"help": "search: cap each parent's speed scale so its peak lateral acceleration stays within this, m/s^2 (0: no cap)"})
    search_keep_speed: bool = field(default=True, metadata={"help": "search: move every denoised sample along its own path back to its anchor's / parent's distance travelled at each waypoint (before the projection)"})
    search_max_lateral_acc: float = field(default=MAX_ABS_LAT_ACCEL, metadata={"help": "search: a sample becomes a parent only if its peak |lateral acceleration| over its 8 waypoint steps is within this, m/s^2 (the select stage's max_lateral_acc; 0: no bar)"})
    search_residual_scale: float = field(default=1.0, metadata={"help": "search: keep this fraction of the planner step's change to each anchor / parent (after search_smooth_residual), 0..1"})
    search_along_path: list[str] = field(default_factory=list, metadata={"help": "search (default none: every sample takes the planner step): anchor path kinds (pdm, route, human, left-lane, right-lane) whose samples and all their descendants take the planner step only along their parent's path (no lateral bending; with search_keep_speed the parent's progress is then restored); the perturbations still retime and shift them"})
    anchor_offsets: list[float] = field(default_factory=lambda: [-0.5, 0.0, 0.5], metadata={"help": "search: lateral offsets of the route-centerline anchor paths, m (left positive)"})
    anchor_speed_fractions: list[float] = field(default_factory=lambda: [0.2, 0.4, 0.6, 0.8, 1.0], metadata={"help": "search: anchor target speeds as fractions of the speed limit (fallback 15 m/s)"})
    anchor_human_scales: list[float] = field(default_factory=lambda: [0.8, 1.0, 1.2], metadata={"help": "search: anchor speed profiles as scaled copies of the human's"})
    anchor_human_path: bool = field(default=True, metadata={"help": "search: also anchor on the human GT's own path (its line through the lane) x every speed profile"})
    anchor_blend_s: float = field(default=6.0, metadata={"help": "search: the ego's lateral offset from an anchor path fades out over this many seconds (smoothstep; longer: gentler re-centring)"})
    anchor_max_lateral_acc: float = field(default=0.0, metadata={"help": "search: keep only anchors whose peak lateral acceleration (2 Hz) is within this, m/s^2, where any is; 0: all"})
    anchor_min_travel: float = field(default=0.9, metadata={"help": "search: keep only anchors (PDM-Closed's included) that travel in 4 s at least this fraction of what PDM-Closed's EP reference travels (where that is over EP's 5 m floor and any anchor does); 0: all"})


def _search_settings(config: ExpandConfig) -> SearchSettings:
    """The search sampler's settings from the stage options (raises ValueError on inconsistent ones)."""
    return SearchSettings(tuple(config.search_round_sizes), tuple(config.search_noise_scales), tuple(config.search_start_steps),
                          config.search_scene_budget, config.search_smooth_basis, tuple(config.search_speed_range),
                          config.search_perturb_lateral, config.search_project, config.search_pass_bar,
                          config.search_keep_speed, config.search_smooth_residual,
                          config.search_perturb_shrink, config.search_lateral_acc, config.search_residual_scale,
                          tuple(config.search_along_path), config.search_max_lateral_acc)


def _anchor_settings(config: ExpandConfig) -> AnchorSettings:
    """The search sampler's anchor options from the stage options (raises ValueError on bad ones)."""
    return AnchorSettings(tuple(config.anchor_offsets), tuple(config.anchor_speed_fractions), tuple(config.anchor_human_scales),
                          config.anchor_min_travel, config.anchor_max_lateral_acc, config.anchor_human_path, config.anchor_blend_s)


@functools.lru_cache(maxsize=4)
def _cached_planner(spec: str, checkpoint: str, stamp: tuple[int, int], device: str, options: tuple[tuple[str, Any], ...]) -> Planner:
    """One planner per process and (spec, checkpoint file version ``stamp``, device, sampler options)."""
    planner = load_planner(spec, checkpoint, device, **dict(options))
    log.info("model loaded: planner %s on %s in pid %d", spec or checkpoint, device, os.getpid())
    return planner


def _file_stamp(path: str) -> tuple[int, int]:
    p = Path(path)
    if not path or not p.is_file():
        return (0, 0)
    st = p.stat()
    return (st.st_mtime_ns, st.st_size)


def _read_tokens_file(path: str) -> set[str]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"challenging_tokens_file {p} does not exist")
    return {line.strip() for line in p.read_text().splitlines() if line.strip() and not line.startswith("#")}


def _challenging_from_filter(path: Path) -> set[str]:
    table = pq.read_table(str(path))
    missing = [c for c in ("token", "challenging") if c not in table.column_names]
    if missing:
        raise ValueError(f"{path}: filter shard lacks column(s) {missing}")
    tokens = table.column("token").to_pylist()
    flags = table.column("challenging").to_pylist()
    return {t for t, c in zip(tokens, flags) if c}


class ExpandStage(Stage):
    name = "expand"
    holds_model = True
    config_cls = ExpandConfig
    inputs = ("ingest",)
    optional_inputs = ("filter",)
    output_prefix = "candidates"
    description = "sample intra-/inter-intent candidate trajectories with scaled DDIM noise"

    @staticmethod
    def checkpoint_path(config: ExpandConfig, ctx: RunContext) -> str:
        if config.checkpoint:
            return config.checkpoint
        return str(ctx.stage_output_dir("train-planner") / CHECKPOINT_NAME) if not config.planner else ""

    def plan(self, config: ExpandConfig, ctx: RunContext) -> list[ShardTask]:
        for intent in config.inter_intents:
            if intent not in COMMANDS:
                raise ValueError(f"expand: inter_intents has {intent!r}; expected names from {COMMANDS}")
        if config.k < 0 or config.k_inter < 0 or not config.noise_scales or any(s < 0 for s in config.noise_scales):
            raise ValueError("expand: k and k_inter must be >= 0 and noise_scales a non-empty list of values >= 0")
        if config.sampler not in SAMPLERS:
            raise ValueError(f"expand: sampler {config.sampler!r}; expected one of {SAMPLERS}")
        _search_settings(config)  # validates the search options
        _anchor_settings(config)
        if config.precision not in PRECISIONS:
            raise ValueError(f"expand: precision {config.precision!r}; expected one of {PRECISIONS}")
        tasks = super().plan(config, ctx)
        extra = {}
        ckpt = self.checkpoint_path(config, ctx)
        if ckpt and Path(ckpt).exists():
            extra["planner-checkpoint"] = [Path(ckpt)]
        elif not config.planner:  # a plug-in planner may take a non-file checkpoint (a model id, a URL)
            raise FileNotFoundError(f"expand: planner checkpoint {ckpt} does not exist; run `fte train-planner` first or pass --checkpoint")
        if config.challenging_tokens_file:
            extra["challenging-tokens"] = [Path(config.challenging_tokens_file)]
        for task in tasks:  # listed as inputs so a new checkpoint or token list re-runs the shards
            task.inputs.update(extra)
        return tasks

    def _sampler_options(self, config: ExpandConfig) -> tuple[tuple[str, Any], ...]:
        precision = () if config.planner else (("precision", config.precision),)
        return precision + (
            ("num_steps", config.num_steps),
            ("eta", config.eta),
            ("noise_clip", config.noise_clip),
            ("min_std", config.min_std),
            ("scale_initial_noise", config.scale_initial_noise),
        )

    def run_shard(self, task: ShardTask, config: ExpandConfig, ctx: RunContext) -> ShardResult:
        if config.threads > 0:
            torch.set_num_threads(config.threads)
        source = str(task.input_path("ingest"))
        scenes = list(read_scenes(source))
        challenging: set[str] = set()
        if task.input_paths("filter"):
            challenging |= _challenging_from_filter(task.input_path("filter"))
        if config.challenging_tokens_file:
            challenging |= _read_tokens_file(config.challenging_tokens_file)
        ckpt = self.checkpoint_path(config, ctx)
        planner = _cached_planner(config.planner, ckpt, _file_stamp(ckpt), ctx.device, self._sampler_options(config))
        table, failures, stats = self.expand(planner, scenes, challenging, config, ctx, source, f"expand shard {task.index}")
        return ShardResult(table=table, failures=failures, stats=stats)

    def expand(self, planner: Planner, scenes: list[Scene], challenging: set[str], config: ExpandConfig, ctx: RunContext,
               source: str, desc: str = "expand") -> tuple[pa.Table, list[Failure], dict[str, Any]]:
        """Candidates of ``scenes`` (``challenging``: tokens that also get inter-intent groups) with
        ``config.sampler``: the candidates table, per-item failures and the shard stats."""
        failures: list[Failure] = []
        columns: dict[str, list] = {name: [] for name in CANDIDATE_SCHEMA.names if name != "poses"}
        poses: list[np.ndarray] = []
        extra: dict[str, Any] = {}
        start = time.perf_counter()
        if config.sampler == "ddim":
            self._run_ddim(desc, config, ctx, planner, scenes, challenging, source, failures, columns, poses)
        else:
            extra = self._run_search(desc, config, ctx, planner, scenes, challenging, source, failures, columns, poses)
        seconds = time.perf_counter() - start
        arrays = [pa.array(columns[name], type=CANDIDATE_SCHEMA.field(name).type) for name in CANDIDATE_SCHEMA.names if name != "poses"]
        pose_arr = poses_to_arrow(np.concatenate(poses) if poses else np.zeros((0, 8, 3)))
        table = pa.Table.from_arrays(arrays + [pose_arr], schema=CANDIDATE_SCHEMA)
        rows = table.num_rows
        stats = {"rows": rows, "scenes": len(scenes), "challenging": len({s.token for s in scenes} & challenging),
                 "samples_per_s": round(rows / seconds, 1) if seconds > 0 else None, "sampler": config.sampler, **extra}
        return table, failures, stats

    def _run_ddim(self, desc: str, config: ExpandConfig, ctx: RunContext, planner: Planner, scenes: list[Scene],
                  challenging: set[str], source: str, failures: list[Failure], columns: dict[str, list], poses: list[np.ndarray]) -> None:
        """The paper's sampler: k (k_inter) scaled-noise DDIM samples per (scene, intent) and noise scale."""
        jobs: list[tuple[Scene, str, str, int]] = []  # (scene, intent, kind, k)
        for scene in scenes:
            own = scene.ego.command_name
            if config.k:
                jobs.append((scene, own, "intra", config.k))
            if scene.token in challenging and config.k_inter:
                jobs += [(scene, intent, "inter", config.k_inter) for intent in config.inter_intents if intent != own]
        failed_tokens: set[str] = set()
        total = len(config.noise_scales) * len(jobs)
        bar = ctx.progress(range(total), desc=desc, total=total, unit="group")
        for scale in config.noise_scales:
            for b in range(0, len(jobs), config.batch_groups):
                batch = [j for j in jobs[b : b + config.batch_groups] if j[0].token not in failed_tokens]
                for (scene, intent, kind, k), out in self._sample_batch(planner, batch, scale, ctx.seed, source, failures, failed_tokens):
                    seeds = sample_seeds(ctx.seed, scene.token, intent, scale, k)
                    columns["token"] += [scene.token] * k
                    columns["candidate_id"] += [f"{scene.token}:{intent}:{scale:g}:{i}" for i in range(k)]
                    columns["intent"] += [intent] * k
                    columns["kind"] += [kind] * k
                    columns["noise_scale"] += [float(scale)] * k
                    columns["sample_index"] += list(range(k))
                    columns["seed"] += seeds.tolist()
                    columns["round"] += [0] * k
                    columns["parent"] += [""] * k
                    poses.append(out)
                bar.update(len(jobs[b : b + config.batch_groups]))
        bar.close()

    def _run_search(self, desc: str, config: ExpandConfig, ctx: RunContext, planner: Planner, scenes: list[Scene],
                    challenging: set[str], source: str, failures: list[Failure], columns: dict[str, list], poses: list[np.ndarray]) -> dict[str, Any]:
        """Route-anchored truncated diffusion with the scorer in the loop (planner/search.py); returns the stats."""
        if not hasattr(planner, "refine_features"):
            raise TypeError(f"expand: --sampler search needs a planner with features() and refine_features() (got {type(planner).__name__}; use --sampler ddim)")
        settings = _search_settings(config)
        anchors = _anchor_settings(config)
        groups, infeasible, failed = build_groups(scenes, challenging, config.k > 0, config.inter_intents if config.k_inter else [],
                                                  anchors, SCORER_CONFIG, settings)
        failures += [Failure(source=source, error=error, scene=token, field="scene") for token, error in failed]
        bar = ctx.progress(range(len(groups)), desc=desc, total=len(groups), unit="group")
        done: list[tuple[Group, GroupResult]] = []
        for b in range(0, len(groups), config.batch_groups):
            batch = groups[b : b + config.batch_groups]
            try:
                done += list(zip(batch, search(planner, batch, settings, ctx.seed, SCORER_CONFIG)))
            except Exception:  # isolate the bad group(s)
                for g in batch:
                    try:
                        done += list(zip([g], search(planner, [g], settings, ctx.seed, SCORER_CONFIG)))
                    except Exception as exc:
                        failures.append(Failure(source=source, error=f"{type(exc).__name__}: {exc}", scene=g.scene.token, field=getattr(exc, "field", None)))
            bar.update(len(batch))
        bar.close()
        for g, res in done:
            n = len(res.rounds)
            columns["token"] += [g.scene.token] * n
            columns["candidate_id"] += [candidate_id(g.scene.token, g.intent, int(r), int(i)) for r, i in zip(res.rounds, res.indices)]
            columns["intent"] += [g.intent] * n
            columns["kind"] += [g.kind] * n
            columns["noise_scale"] += res.scales.tolist()
            columns["sample_index"] += res.indices.tolist()
            columns["seed"] += res.seeds.tolist()
            columns["round"] += res.rounds.tolist()
            columns["parent"] += res.parents
            poses.append(res.poses)
        per_intent: dict[str, dict[str, int]] = {}
        for g in groups:
            per_intent.setdefault(f"{g.kind}:{g.intent}", {"groups": 0, "infeasible": 0})["groups"] += 1
        own = {s.token: s.ego.command_name for s in scenes}
        for token, intent, _ in infeasible:
            kind = "intra" if intent == own[token] else "inter"
            per_intent.setdefault(f"{kind}:{intent}", {"groups": 0, "infeasible": 0})["infeasible"] += 1
        stopped = [res.stopped for _, res in done if res.stopped >= 0]
        return {"groups": len(groups), "scorer_calls": int(sum(len(res.rounds) for _, res in done)),
                "stopped_groups": {f"round{r}": stopped.count(r) for r in sorted(set(stopped))},
                "widened_groups": sum(res.widened for _, res in done),
                "intents": dict(sorted(per_intent.items())), "infeasible": [list(x) for x in infeasible]}

    @staticmethod
    def _sample_batch(
        planner: Planner, batch: list[tuple[Scene, str, str, int]], scale: float, run_seed: int, source: str,
        failures: list[Failure], failed_tokens: set[str],
    ) -> list[tuple[tuple[Scene, str, str, int], np.ndarray]]:
        """Samples a batch grouped by k; a failing call is retried job by job so only bad scenes are skipped."""
        results = []
        for k in sorted({j[3] for j in batch}):
            group = [j for j in batch if j[3] == k]
            try:
                out = ExpandStage._call(planner, group, k, scale, run_seed)
                results += list(zip(group, out))
                continue
            except Exception:  # isolate the bad scene(s) below
                pass
            for job in group:
                if job[0].token in failed_tokens:
                    continue
                try:
                    results.append((job, ExpandStage._call(planner, [job], k, scale, run_seed)[0]))
                except Exception as exc:
                    failed_tokens.add(job[0].token)
                    failures.append(Failure(source=source, error=f"{type(exc).__name__}: {exc}", scene=job[0].token, field=getattr(exc, "field", None)))
        order = {id(j): i for i, j in enumerate(batch)}
        return sorted(results, key=lambda r: order[id(r[0])])

    @staticmethod
    def _call(planner: Planner, group: list[tuple[Scene, str, str, int]], k: int, scale: float, run_seed: int) -> np.ndarray:
        seeds = np.stack([sample_seeds(run_seed, s.token, intent, scale, k) for s, intent, _, _ in group])
        out = np.asarray(planner.sample([j[0] for j in group], [j[1] for j in group], k, scale, seeds), dtype=np.float64)
        if out.shape != (len(group), k, 8, 3):
            raise ValueError(f"planner returned shape {out.shape}, expected {(len(group), k, 8, 3)}")
        if not np.all(np.isfinite(out)):
            raise ValueError("planner returned non-finite poses")
        return out
