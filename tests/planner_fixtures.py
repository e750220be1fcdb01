"""Hand-built scenes for the planner tests: an intersection where the command decides the path.

Each scene has a straight lane ahead plus a left and a right turn lane (arcs of radius 12-20 m); the
logged future follows the lane of the scene's command at a constant speed. The map does not depend on
the command, so a planner that turns the right way has to use the command.
"""

from __future__ import annotations

import numpy as np

from fte_pipeline.scene.datatypes import (
    AGENT_TIMES,
    COMMANDS,
    EGO_FUTURE_TIMES,
    EGO_HISTORY_TIMES,
    Agents,
    EgoState,
    MapData,
    Ragged,
    Route,
    Scene,
)


def _path(kind: str, s: np.ndarray, radius: float) -> np.ndarray:
    """(n, 3) poses at arc lengths ``s`` along a straight line or a left/right arc of ``radius``."""
    if kind == "straight":
        return np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=-1)
    sign = 1.0 if kind == "left" else -1.0
    ang = s / radius
    return np.stack([radius * np.sin(ang), sign * radius * (1 - np.cos(ang)), sign * ang], axis=-1)


def make_scene(i: int, command: str | None = None, log_id: str | None = None) -> Scene:
    """Scene ``i`` (deterministic in ``i``); the command cycles left/straight/right unless given."""
    rng = np.random.default_rng(i)
    command = command or ("left", "straight", "right")[i % 3]
    speed = float(rng.uniform(4.0, 9.0))
    radius = float(rng.uniform(12.0, 20.0))
    hist = np.stack([EGO_HISTORY_TIMES * speed, np.zeros(4), np.zeros(4)], axis=-1)
    future = _path(command, EGO_FUTURE_TIMES * speed, radius)
    one_hot = np.zeros(4, dtype=np.int8)
    one_hot[COMMANDS.index(command)] = 1
    ego = EgoState(
        history_poses=hist,
        history_velocities=np.tile([speed, 0.0], (4, 1)),
        history_accelerations=np.zeros((4, 2)),
        future_poses=future,
        size=np.array([4.5, 1.9, 1.6]),
        command=one_hot,
        command_source="gt_future",
        global_pose=np.array([100.0 * i, 0.0, 0.0]),
    )
    s = np.linspace(0, 40, 21)
    lines = [np.concatenate([np.stack([np.linspace(-20, 0, 5), np.zeros(5)], -1), _path(k, s, radius)[1:, :2]]) for k in ("straight", "left", "right")]
    n_agents = 3
    t = AGENT_TIMES[None, :]
    ax = rng.uniform(10, 40, n_agents)[:, None] + rng.uniform(-2, 2, n_agents)[:, None] * t
    ay = rng.choice([-3.5, 3.5], n_agents)[:, None] + 0 * t
    agent_poses = np.stack([ax, ay, np.zeros_like(ax)], axis=-1)
    agents = Agents(
        ids=np.array([f"a{j}" for j in range(n_agents)], dtype=object),
        types=np.array(["vehicle"] * n_agents, dtype=object),
        sizes=np.tile([4.5, 1.9, 1.6], (n_agents, 1)),
        poses=agent_poses,
        velocities=np.zeros((n_agents, len(AGENT_TIMES), 2)),
        valid=np.ones((n_agents, len(AGENT_TIMES)), dtype=bool),
    )
    m = len(lines)
    map_data = MapData(
        lane_ids=np.array([f"l{j}" for j in range(m)], dtype=object),
        lane_centerlines=Ragged.from_list(lines),
        lane_polygons=Ragged.from_list([np.zeros((0, 2))] * m),
        lane_is_intersection=np.array([False, True, True]),
        lane_types=np.array(["VEHICLE"] * m, dtype=object),
        lane_left_marks=np.array(["NONE"] * m, dtype=object),
        lane_right_marks=np.array(["NONE"] * m, dtype=object),
        lane_successors=Ragged.from_list([np.zeros(0)] * m, (), np.int64),
        lane_predecessors=Ragged.from_list([np.zeros(0)] * m, (), np.int64),
        lane_left_neighbors=-np.ones(m, dtype=np.int64),
        lane_right_neighbors=-np.ones(m, dtype=np.int64),
        area_ids=np.zeros(0, dtype=object),
        area_layers=np.zeros(0, dtype=np.int8),
        area_polygons=Ragged.empty(),
        area_holes=Ragged.empty(),
        area_hole_owner=np.zeros(0, dtype=np.int64),
    )
    route = Route(lane_ids=np.zeros(0, dtype=object), centerline=np.zeros((0, 3)), source="gt_future")
    return Scene(
        token=f"{i:016x}",
        log_id=log_id or f"log{i // 6}",
        source="synthetic",
        map_location="test",
        timestamp_us=1_000_000 * i,
        license="CC0",
        ego=ego,
        agents=agents,
        map=map_data,
        route=route,
    )


def make_scenes(n: int, start: int = 0) -> list[Scene]:
    return [make_scene(i) for i in range(start, start + n)]


def write_ingest(run_dir, scenes: list[Scene], num_shards: int = 2) -> list:
    """Writes ``scenes`` as the completed ``ingest`` stage of ``run_dir`` (shards + manifest); returns the shard paths."""
    from pathlib import Path

    from fte_pipeline.runner.atomic import atomic_write_json, atomic_write_parquet
    from fte_pipeline.runner.manifest import manifest_path
    from fte_pipeline.scene.io import scenes_to_table

    stage_dir = Path(run_dir) / "ingest"
    shards, paths = {}, []
    for i in range(num_shards):
        name = f"scenes-{i:05d}-of-{num_shards:05d}.parquet"
        atomic_write_parquet(stage_dir / name, scenes_to_table(scenes[i::num_shards]))
        shards[name] = {"index": i, "status": "done"}
        paths.append(stage_dir / name)
    atomic_write_json(manifest_path(stage_dir), {"stage": "ingest", "status": "complete", "shards": shards})
    return paths


class StraightLinePlanner:
    """A plug-in planner for the interface tests: constant speed along x, spread by noise_scale * N(0, 1) in y."""

    def __init__(self, speed: float):
        self.speed = speed

    @classmethod
    def load(cls, checkpoint: str, device: str = "cpu", **options) -> "StraightLinePlanner":
        return cls(float(checkpoint or 5.0))

    def sample(self, scenes, intents, k, noise_scale, seeds):
        out = np.zeros((len(scenes), k, 8, 3))
        for b, scene in enumerate(scenes):
            if not np.isfinite(scene.ego.velocity).all():
                raise ValueError(f"scene {scene.token}: bad velocity")
            for j in range(k):
                rng = np.random.default_rng(int(seeds[b, j]))
                out[b, j, :, 0] = EGO_FUTURE_TIMES * self.speed
                out[b, j, :, 1] = noise_scale * rng.normal()
        return out
