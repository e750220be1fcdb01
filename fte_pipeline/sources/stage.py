"""The ``ingest`` stage: raw driving logs of every configured source -> canonical scene shards.

Planning lists each source's raw items (``SourceAdapter.discover``, sorted) and groups
``logs_per_shard`` consecutive items of one source into a task, or splits each item into
``parts_per_log`` tasks (part ``k`` of a log builds the contiguous ``k``-th share of its windows,
:func:`~fte_pipeline.sources.windowing.part_range`; planning reads no log). Task ``i`` of ``N`` writes
``scenes-0000i-of-0000N.parquet`` (one row per scene, the codec of docs/data-model.md). A task
loads each item into a :class:`~fte_pipeline.sources.base.Recording`, cuts its windows
(:mod:`fte_pipeline.sources.windowing`) and validates every scene. Bad input never stops the run:
an unreadable item, an unusable window or a scene failing validation is skipped and recorded as
a ``Failure`` naming the file, scene and field; a bad agent is dropped and its scene kept. A failure
of a whole item is recorded by its part 0 only (every part reads the item and fails alike).

A source root may be an object-store URI (``av2:s3://bucket/av2/sensor/train``): planning lists the store
(``SourceAdapter.discover_keys``) and a task's items are URIs, whose objects the task pulls into the node's
mirror (:mod:`fte_pipeline.sources.store_mirror`) before building them as local files; failures name the URIs.
"""

from __future__ import annotations

from collections import Counter

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from fte_pipeline.runner.config import PACKAGE_ROOT
from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage
from fte_pipeline.scene.datatypes import NUM_FUTURE, NUM_HISTORY, Agents, EgoState, MapData, Ragged, Route, Scene
from fte_pipeline.scene.io import scenes_to_table
from fte_pipeline.scene.validate import validate_scene
from fte_pipeline.runner.storage import is_uri, split_uri
from fte_pipeline.sources.base import SourceAdapter, SourceError
from fte_pipeline.sources.registry import get_adapter
from fte_pipeline.sources.store_mirror import Mirrors, SourceMirror, join_key, relative_keys
from fte_pipeline.sources.windowing import WindowConfig

REPO_ROOT = PACKAGE_ROOT.parent
#: the bundled sample (data/sample/README.md).
DEFAULT_SOURCES = ({"type": "av2", "root": "data/sample/av2"}, {"type": "scenarionet", "root": "data/sample/nuscenes"})


@dataclass
class IngestConfig:
    """Options of ``fte ingest`` (defaults equal ``stages/ingest.yaml``)."""

    sources: list[dict] = field(
        default_factory=lambda: [dict(s) for s in DEFAULT_SOURCES],
        metadata={
            "help": "raw data to ingest: a list of {type, root} (type = an adapter of fte_pipeline.sources.registry; "
            "a relative root is looked up in the working directory, then in the repository); on the command line "
            "give TYPE:ROOT items, e.g. --sources av2:../shared/data/av2/sensor"
        },
    )
    stride_s: float = field(default=0.5, metadata={"help": "seconds between consecutive scene t0 (multiple of 0.1)"})
    map_radius: float = field(default=100.0, metadata={"help": "metres around the ego t0 within which map objects are kept"})
    agent_radius: float = field(
        default=60.0, metadata={"help": "metres; an object is kept if this close to the ego at any step of the window"}
    )
    camera_windows: bool = field(
        default=True,
        metadata={"help": "also cut a scene at every camera frame lacking the full 1.5 s history (history extrapolated)"},
    )
    logs_per_shard: int = field(default=1, metadata={"help": "raw logs (items) per output shard / task"})
    parts_per_log: int = field(
        default=1,
        metadata={
            "help": "split every raw log into this many tasks / shards, each building a contiguous share of the log's "
            "windows (same scenes as 1, in finer shards; each part re-reads its log); needs logs_per_shard 1"
        },
    )
    navsim_scene_filter: str = field(
        default="",
        metadata={
            "help": "navsim sources: a NAVSIM scene-filter YAML (navtrain, navtest, navmini, ... as a path, or a name "
            "looked up in $NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/train_test_split/scene_filter); "
            "empty = NAVSIM's SceneFilter defaults (4 history + 10 future frames, non-overlapping, has_route)"
        },
    )
    navsim_maps_root: str = field(
        default="", metadata={"help": "navsim sources: the nuPlan maps folder (nuplan-maps-v1.0.json + <location>/<version>/map.gpkg); empty = $NUPLAN_MAPS_ROOT"}
    )
    navsim_sensor_root: str = field(
        default="",
        metadata={"help": "navsim sources: sensor_blobs/<split> folder for CAM_F0; empty = <root>/../../sensor_blobs/<split name of root>"},
    )
    max_scenes: int = field(
        default=0,
        metadata={"help": "navsim sources: at most this many scenes, logs in sorted order (0 = the scene filter's max_scenes, else no limit)"},
    )


@dataclass(frozen=True)
class SourceSpec:
    type: str
    root: str


def parse_sources(items: list[Any]) -> list[SourceSpec]:
    """``{type, root}`` dicts or ``"type:root"`` strings -> specs; raises ValueError naming a bad item."""
    out = []
    for item in items:
        if isinstance(item, dict) and set(item) == {"type", "root"}:
            out.append(SourceSpec(str(item["type"]), str(item["root"])))
        elif isinstance(item, str) and ":" in item:
            kind, _, root = item.partition(":")
            out.append(SourceSpec(kind, root))
        else:
            raise ValueError(f"ingest.sources: {item!r} is neither {{type, root}} nor 'type:root'")
    return out


def resolve_root(root: str) -> Path:
    """An absolute path, or a relative one under the working directory, else under the repository."""
    path = Path(root).expanduser()
    if path.is_absolute() or path.exists():
        return path.resolve()
    return (REPO_ROOT / path).resolve()


def window_config(config: IngestConfig, part: int = 0) -> WindowConfig:
    """The windowing options of ``config`` for part ``part`` of each log."""
    return WindowConfig(
        stride_s=config.stride_s, map_radius=config.map_radius, agent_radius=config.agent_radius,
        camera_windows=config.camera_windows, parts=config.parts_per_log, part=part,
    )


def _empty_scene_table() -> pa.Table:
    """A zero-row table with the column types of a real scene shard (for shards whose every item failed)."""
    empty2 = Ragged.empty((2,))
    empty_i = Ragged.empty((), np.int64)
    strs = np.zeros(0, dtype=object)
    no_lanes = MapData(
        lane_ids=strs, lane_centerlines=empty2, lane_polygons=empty2, lane_is_intersection=np.zeros(0, bool),
        lane_types=strs, lane_left_marks=strs, lane_right_marks=strs, lane_successors=empty_i, lane_predecessors=empty_i,
        lane_left_neighbors=np.zeros(0, np.int64), lane_right_neighbors=np.zeros(0, np.int64), area_ids=strs,
        area_layers=np.zeros(0, np.int8), area_polygons=empty2, area_holes=empty2, area_hole_owner=np.zeros(0, np.int64),
    )
    ego = EgoState(
        history_poses=np.zeros((NUM_HISTORY, 3)), history_velocities=np.zeros((NUM_HISTORY, 2)),
        history_accelerations=np.zeros((NUM_HISTORY, 2)), future_poses=np.zeros((NUM_FUTURE, 3)), size=np.ones(3),
        command=np.zeros(4, np.int8), command_source="gt_future", global_pose=np.zeros(3),
    )
    prototype = Scene("0" * 16, "", "", "", 0, "", ego, Agents.empty(), no_lanes, Route(strs, np.zeros((0, 3)), "gt_future"))
    return scenes_to_table([prototype]).slice(0, 0)


def _discover(adapter: SourceAdapter, spec: SourceSpec) -> list[Path | str]:
    """The source's raw items: local paths, or for a root on an object store the items' URIs (from one listing)."""
    if is_uri(spec.root):
        mirror = SourceMirror(spec.root)
        root = split_uri(spec.root)[1]
        keys = relative_keys(mirror.files_below(root), root)
        if not keys:
            raise FileNotFoundError(f"ingest source {spec.type!r}: root {spec.root!r} holds no objects")
        return [mirror.uri(join_key(root, k)) for k in adapter.discover_keys(keys, lambda k: _read(mirror, join_key(root, k)))]
    root = resolve_root(spec.root)
    if not root.exists():
        raise FileNotFoundError(f"ingest source {spec.type!r}: root {spec.root!r} ({root}) does not exist")
    return list(adapter.discover(root))


def _read(mirror: SourceMirror, key: str) -> bytes:
    data = mirror.store.read_bytes(key)
    if data is None:
        raise SourceError(mirror.uri(key), "listed, but gone from the store when read")
    return data


def _pull_item(adapter: SourceAdapter, mirror: SourceMirror, uri: str) -> Path:
    """Pulls the objects ``adapter`` reads for the item at ``uri`` into the node's mirror; returns the item's path there.

    Raises FileNotFoundError (an object vanished since planning), ValueError (one changed) or the store's error.
    """
    key = mirror.key(uri)
    objects = adapter.item_objects(key, mirror)
    if not objects:
        raise FileNotFoundError(f"{uri}: no such object or prefix in the store (deleted since planning?)")
    mirror.pull(objects)
    return mirror.local(key)


def _on_store(failure: Failure, mirror: SourceMirror) -> Failure:
    """``failure`` naming the store's URIs instead of the mirror's paths."""
    return replace(failure, source=mirror.to_uri(failure.source), error=mirror.to_uri(failure.error))


class IngestStage(Stage):
    name = "ingest"
    config_cls = IngestConfig
    output_prefix = "scenes"
    description = "real driving logs (AV2, ScenarioNet, ...) -> canonical NAVSIM-style scene shards"

    def plan(self, config: IngestConfig, ctx: RunContext) -> list[ShardTask]:
        if config.logs_per_shard < 1 or config.parts_per_log < 1:
            raise ValueError(f"ingest.logs_per_shard and parts_per_log must be >= 1, got {config.logs_per_shard} "
                             f"and {config.parts_per_log}")
        if config.logs_per_shard > 1 and config.parts_per_log > 1:
            raise ValueError(f"ingest: logs_per_shard={config.logs_per_shard} groups logs into shards and "
                             f"parts_per_log={config.parts_per_log} splits them; set one of them to 1")
        groups: list[tuple[str, list[Path | str]]] = []
        for spec in parse_sources(config.sources):
            adapter = get_adapter(spec.type)
            adapter.configure(config)
            items = _discover(adapter, spec)
            if not items:
                raise FileNotFoundError(f"ingest source {spec.type!r}: no raw logs found below {spec.root}")
            for k in range(0, len(items), config.logs_per_shard):
                groups += [(spec.type, list(items[k : k + config.logs_per_shard]))] * config.parts_per_log
        n = len(groups)
        return [
            ShardTask(i, n, {kind: items}, output=f"{self.output_prefix}-{i:05d}-of-{n:05d}.parquet")
            for i, (kind, items) in enumerate(groups)
        ]

    def run_shard(self, task: ShardTask, config: IngestConfig, ctx: RunContext) -> ShardResult:
        ((kind, items),) = task.inputs.items()
        adapter = get_adapter(kind)
        adapter.configure(config)
        part = task.index % config.parts_per_log  # plan() lays out each log's parts 0 ... P - 1 consecutively
        wcfg = window_config(config, part)
        scenes: list[Scene] = []
        failures: list[Failure] = []
        mirrors = Mirrors()
        for item in ctx.progress(items, desc=f"ingest {kind} [{task.index + 1}/{task.num_tasks}]", unit="log"):
            mirror = mirrors(str(item)) if is_uri(item) else None
            # a store error, or an object changed since planning, fails the task (redone on resume), never drops the log
            local = Path(item) if mirror is None else _pull_item(adapter, mirror, str(item))
            found: list[Failure] = []
            try:
                built, dropped = adapter.build_scenes(local, wcfg)
            except Exception as exc:  # a defect of this item's data: record it (once per item), go on with the rest
                if part == 0:
                    found.append(Failure(exc.source, exc.detail, exc.scene, exc.field) if isinstance(exc, SourceError)
                                 else Failure(str(item), f"{type(exc).__name__}: {exc}"))
                else:
                    ctx.logger().warning("ingest: %s part %d: %s (recorded by part 0)", item, part, exc)
                built, dropped = [], []
            found.extend(dropped)
            for scene in built:
                problems = validate_scene(scene)
                if problems:
                    found.extend(Failure(str(item), p.message, p.scene, p.field) for p in problems)
                else:
                    scenes.append(scene)
            failures += found if mirror is None else [_on_store(f, mirror) for f in found]
        table = scenes_to_table(scenes) if scenes else _empty_scene_table()
        return ShardResult(
            table=table,
            failures=failures,
            stats={
                "scenes_per_source": dict(sorted(Counter(s.source for s in scenes).items())),
                "licenses": dict(sorted({s.source: s.license for s in scenes}.items())),
                "logs": len(items) if part == 0 else 0,
                "rows": len(scenes),
                **({"part": [part, config.parts_per_log]} if config.parts_per_log > 1 else {}),
            },
        )

    def finalize(self, config: IngestConfig, ctx: RunContext, manifest: dict[str, Any]) -> dict[str, Any]:
        counts: dict[str, int] = {}
        licenses: dict[str, str] = {}
        for entry in manifest["shards"].values():
            licenses.update(entry.get("stats", {}).get("licenses", {}))
            for dataset, n in entry.get("stats", {}).get("scenes_per_source", {}).items():
                counts[dataset] = counts.get(dataset, 0) + int(n)
        counts = dict(sorted(counts.items()))
        log = ctx.logger()
        for dataset, n in counts.items():
            log.info("ingest: %d scenes from %s", n, dataset)
        return {"summary": {
            "scenes_per_source": counts, "licenses": dict(sorted(licenses.items())), "num_scenes": sum(counts.values()),
            "num_failures": manifest["num_failures"],
        }}
