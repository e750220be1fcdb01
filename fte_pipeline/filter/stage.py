"""The ``filter`` stage: flag challenging scenes (several feasible maneuvers) with the paper's VLM prompt.

Per scene shard it builds the paper's request around the scene's front camera image (or, without one,
the BEV raster of :mod:`fte_pipeline.filter.bev_view`, or on request the pseudo front view of
:mod:`fte_pipeline.filter.front_view`), asks the configured backend, and parses the
answer with :func:`fte_pipeline.filter.parse.parse_answer`. An answer that does not parse is asked again
(``parse_retries`` times, sampling at ``retry_temperature`` with a per-scene seed); if it still does not
parse the scene is recorded as a ``Failure`` with the raw text and its row has ``challenging`` = null,
never a guessed value (a request that never got an answer is a ``Failure`` with ``field="backend"``).
The default backend ("heuristic") answers from the map and agents.

Output rows (docs/architecture.md): token, challenging, intents (COMMANDS names), non_lane_keeping_intent
("Yes" / "No" / "" when unparsed), summary, backend, view ("camera" / "bev" / "pseudo_front"), raw_response.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from fte_pipeline.filter.bev_view import bev_png
from fte_pipeline.filter.front_view import front_png
from fte_pipeline.filter.heuristic import HeuristicParams, heuristic_answer
from fte_pipeline.filter.parse import AnswerParseError, FilterAnswer, parse_answer
from fte_pipeline.filter.prompt import build_request
from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage
from fte_pipeline.scene.datatypes import Scene
from fte_pipeline.scene.io import read_scenes
from fte_pipeline.vlm.base import VLMRequest, get_backend, shared_backend


#: The paper's share of flagged scenes: 12k of the 103k navtrain scenes.
PAPER_FLAGGED_FRACTION = 12_000 / 103_288

FILTER_SCHEMA = pa.schema(
    [
        ("token", pa.string()),
        ("challenging", pa.bool_()),
        ("intents", pa.list_(pa.string())),
        ("non_lane_keeping_intent", pa.string()),
        ("summary", pa.string()),
        ("backend", pa.string()),
        ("view", pa.string()),
        ("raw_response", pa.string()),
    ]
)


@dataclass
class FilterConfig:
    backend: str = field(default="heuristic", metadata={"help": "VLM backend: heuristic (model-free, default), openai or transformers"})
    model: str = field(default="", metadata={"help": "openai: served model name; transformers: checkpoint folder"})
    base_url: str = field(default="http://127.0.0.1:8000/v1", metadata={"help": "openai: API root of the OpenAI-compatible server"})
    api_key_env: str = field(default="OPENAI_API_KEY", metadata={"help": "openai: environment variable holding the API key (EMPTY if unset)"})
    concurrency: int = field(default=32, metadata={"help": "openai: requests in flight"})
    timeout_s: float = field(default=120.0, metadata={"help": "openai: per-attempt request timeout, seconds"})
    max_retries: int = field(default=3, metadata={"help": "openai: retries (exponential backoff) on timeouts, 429 and 5xx"})
    batch_size: int = field(default=8, metadata={"help": "transformers: requests per generate call"})
    dtype: str = field(default="auto", metadata={"help": "transformers: auto, float32, bfloat16 or float16 (device from --device)"})
    cache_dir: str = field(default="", metadata={"help": "response cache folder; empty: <run>/filter/vlm_cache; 'none': off"})
    view: str = field(
        default="auto",
        metadata={"help": "image shown to the VLM: auto (camera, else BEV), camera, bev or pseudo_front (rendered from the map)"},
    )
    max_pixels: int = field(default=262144, metadata={"help": "downscale images to at most this many pixels before sending"})
    max_tokens: int = field(default=512, metadata={"help": "maximum answer tokens"})
    temperature: float = field(default=0.0, metadata={"help": "first-attempt sampling temperature (0: greedy)"})
    parse_retries: int = field(default=2, metadata={"help": "re-asks after an unparseable answer before recording a failure"})
    retry_temperature: float = field(default=0.7, metadata={"help": "sampling temperature of the re-asks (seeded per scene)"})
    horizon_s: float = field(default=4.0, metadata={"help": "heuristic: look-ahead time for branches / intersections, seconds"})
    min_lookahead_m: float = field(default=10.0, metadata={"help": "heuristic: minimum look-ahead distance, metres"})


def _backend_label(config: FilterConfig) -> str:
    if config.backend == "heuristic":
        return "heuristic"
    model = Path(config.model).name if config.backend == "transformers" else config.model
    return f"{config.backend}:{model}"


def _model_options(config: FilterConfig, ctx: RunContext) -> dict[str, Any]:
    cache = None if config.cache_dir.lower() == "none" else (config.cache_dir or str(ctx.stage_dir / "vlm_cache"))
    if config.backend == "openai":
        return dict(
            model=config.model, base_url=config.base_url, api_key_env=config.api_key_env, concurrency=config.concurrency,
            timeout_s=config.timeout_s, max_retries=config.max_retries, cache_dir=cache, max_pixels=config.max_pixels,
        )
    if config.backend == "transformers":
        return dict(model=config.model, device=ctx.device, dtype=config.dtype, batch_size=config.batch_size, cache_dir=cache, max_pixels=config.max_pixels)
    raise ValueError(f"filter: unknown backend {config.backend!r}; expected heuristic, openai or transformers")


def scene_image(scene: Scene, view: str) -> tuple[bytes, str]:
    """(encoded image, view name) shown to the VLM for ``view`` = auto / camera / bev / pseudo_front.

    "auto" is the camera image when the scene has one, else the BEV raster. Raises ValueError naming the
    scene when ``view == "camera"`` and the scene has no camera image.
    """
    if view == "bev":
        return bev_png(scene), "bev"
    if view == "pseudo_front":
        return front_png(scene), "pseudo_front"
    if view not in ("auto", "camera"):
        raise ValueError(f"filter: view must be auto, camera, bev or pseudo_front, got {view!r}")
    if scene.camera is not None and scene.camera.jpeg:
        return scene.camera.jpeg, "camera"
    if view == "camera":
        raise ValueError(f"scene {scene.token}: has no camera image and view=camera")
    return bev_png(scene), "bev"


def _retry_seed(run_seed: int, token: str, attempt: int) -> int:
    digest = hashlib.sha256(f"filter:{run_seed}:{token}:{attempt}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


class FilterStage(Stage):
    name = "filter"
    holds_model = True
    config_cls = FilterConfig
    inputs = ("ingest",)
    output_prefix = "filter"
    description = "flag challenging scenes with the VLM prompt"

    def run_shard(self, task: ShardTask, config: FilterConfig, ctx: RunContext) -> ShardResult:
        path = task.input_path("ingest")
        scenes = list(read_scenes(path))
        failures: list[Failure] = []
        params = HeuristicParams(horizon_s=config.horizon_s, min_lookahead_m=config.min_lookahead_m)
        by_token = {s.token: s for s in scenes}
        if config.backend == "heuristic":
            backend = get_backend("heuristic", answer_fn=lambda req: heuristic_answer(by_token[req.key], params))
        else:
            backend = shared_backend(config.backend, _model_options(config, ctx))
        label = _backend_label(config)
        attempts = 1 if config.backend == "heuristic" else config.parse_retries + 1  # the rules are deterministic

        items: list[tuple[Scene, bytes | None, str]] = []
        for scene in scenes:
            if config.backend == "heuristic":
                items.append((scene, None, "bev"))  # the rules read the map / agents: the BEV content
                continue
            try:
                image, view = scene_image(scene, config.view)
            except ValueError as exc:
                failures.append(Failure(str(path), str(exc), scene=scene.token, field="camera"))
                continue
            items.append((scene, image, view))

        answers: dict[int, FilterAnswer] = {}
        raw: dict[int, str] = {}
        problems: dict[int, list[str]] = {i: [] for i in range(len(items))}
        pending = list(range(len(items)))
        stats = {"requests": 0, "cached": 0}
        for attempt in range(attempts):
            if not pending:
                break
            requests: list[VLMRequest] = [
                build_request(
                    items[i][1], items[i][0].token, max_tokens=config.max_tokens,
                    temperature=config.temperature if attempt == 0 else config.retry_temperature,
                    seed=None if attempt == 0 else _retry_seed(ctx.seed, items[i][0].token, attempt),
                )
                for i in pending
            ]
            responses = backend.generate(requests)
            stats["requests"] += len(requests)
            still = []
            for i, response in zip(pending, responses):
                stats["cached"] += int(response.cached)
                if not response.ok:
                    problems[i].append(f"attempt {attempt + 1}: backend error: {response.error}")
                    still.append(i)
                    continue
                raw[i] = response.text
                try:
                    answers[i] = parse_answer(response.text)
                except AnswerParseError as exc:
                    problems[i].append(f"attempt {attempt + 1}: {exc}")
                    still.append(i)
            pending = still

        rows = []
        for i, (scene, _image, view) in enumerate(items):
            answer = answers.get(i)
            if answer is None:
                failures.append(
                    Failure(
                        str(path),
                        f"no parseable answer from {label} after {attempts} attempt(s) ({'; '.join(problems[i])}); "
                        f"last raw response: {raw.get(i, '')[:500]!r}",
                        scene=scene.token,
                        field="raw_response" if i in raw else "backend",
                    )
                )
            rows.append(
                {
                    "token": scene.token,
                    "challenging": None if answer is None else answer.non_lane_keeping,
                    "intents": [] if answer is None else answer.intents,
                    "non_lane_keeping_intent": "" if answer is None else ("Yes" if answer.non_lane_keeping else "No"),
                    "summary": "" if answer is None else answer.summary,
                    "backend": label,
                    "view": view,
                    "raw_response": raw.get(i, ""),
                }
            )
        table = pa.Table.from_pylist(rows, schema=FILTER_SCHEMA)
        flagged = sum(1 for r in rows if r["challenging"])
        stats.update(rows=len(rows), flagged=flagged, unparsed=len(items) - len(answers))
        return ShardResult(table=table, failures=failures, stats=stats)

    def finalize(self, config: FilterConfig, ctx: RunContext, manifest: dict[str, Any]) -> dict[str, Any]:
        """Flagged fraction over the scenes with a parsed answer, per-view counts, the paper's reference share."""
        scenes = flagged = parsed = 0
        views: dict[str, int] = {}
        intents: dict[str, int] = {}
        for name in sorted(manifest["shards"]):
            table = pq.read_table(ctx.stage_dir / name, columns=["challenging", "view", "intents"])
            for challenging, view, names in zip(*(table.column(c).to_pylist() for c in ("challenging", "view", "intents"))):
                scenes += 1
                views[view] = views.get(view, 0) + 1
                if challenging is not None:
                    parsed += 1
                    flagged += int(challenging)
                for n in names:
                    intents[n] = intents.get(n, 0) + 1
        summary = {
            "scenes": scenes,
            "parsed": parsed,
            "flagged": flagged,
            "flagged_fraction": round(flagged / parsed, 6) if parsed else None,
            "views": dict(sorted(views.items())),
            "intent_counts": dict(sorted(intents.items())),
            "paper_flagged_fraction": round(PAPER_FLAGGED_FRACTION, 6),
        }
        ctx.logger().info("filter: %d of %d parsed scenes flagged challenging (%s); the paper flags about 12%%", flagged, parsed, summary["flagged_fraction"])
        return {"filter_summary": summary}
