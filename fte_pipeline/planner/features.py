"""Canonical ``Scene`` -> fixed-size float32 arrays for the diffusion planner.

Everything is in the NAVSIM ego rear-axle frame at t0 (x forward, y left), scaled to roughly unit
range. Per scene:

* ``ego``: (EGO_DIM,) history positions (4, 2) / 10 m, history headings (4,) rad, history velocities
  (4, 2) / 10 m/s, history accelerations (4, 2) / 4 m/s^2, ``history_valid`` (4,), speed at t0 / 10 m/s.
* ``agents``: (num_agents, AGENT_DIM) the nearest objects observed at t0 within ``radius``: x, y / 30 m,
  cos/sin heading, vx, vy / 10 m/s, length, width / 5 m, distance / 30 m, object-type one-hot (7);
  ``agent_mask`` (num_agents,) bool marks real rows.
* ``lanes``: (num_lanes, LANE_DIM) the nearest lane-centerline pieces (each lane cut into pieces of
  ``lane_piece_length`` metres of arc, resampled to ``lane_points`` points): points x, y / 30 m (flattened),
  cos/sin of the piece direction, is-intersection, red light at t0, distance / 30 m; ``lane_mask``.
* ``command``: int64 index into ``COMMANDS``.
* ``target``: (8, 3) the logged future (x, y, heading), float32 (the training target).

The route is deliberately *not* encoded: where it is derived from the logged future it would leak the
GT and the planner would learn to ignore the command (the intent we switch).

``mirror=True`` reflects the scene about the ego x axis (y -> -y, heading -> -heading, left <-> right
command); it is exact geometry and is used as a training augmentation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, COMMANDS, NUM_FUTURE, OBJECT_TYPES, Scene

EGO_DIM = 33
AGENT_DIM = 9 + len(OBJECT_TYPES)
POS_SCALE = 30.0
_MIRROR_COMMAND = {COMMANDS.index("left"): COMMANDS.index("right"), COMMANDS.index("right"): COMMANDS.index("left")}


@dataclass(frozen=True)
class FeatureConfig:
    """Token counts and geometry of the scene encoding (stored in checkpoints)."""

    num_agents: int = 16
    num_lanes: int = 32
    lane_points: int = 10
    lane_piece_length: float = 20.0
    radius: float = 60.0

    @property
    def lane_dim(self) -> int:
        return 2 * self.lane_points + 5


class FeatureError(ValueError):
    """A scene field that cannot be encoded (non-finite values, wrong shapes); names scene and field."""

    def __init__(self, token: str, field: str, message: str):
        self.token, self.field = token, field
        super().__init__(f"scene={token} field={field}: {message}")


def command_index(name: str) -> int:
    """Index of a ``COMMANDS`` name ("left", "straight", "right", "unknown")."""
    if name not in COMMANDS:
        raise ValueError(f"unknown intent {name!r}; expected one of {COMMANDS}")
    return COMMANDS.index(name)


def _finite(token: str, field: str, value: np.ndarray) -> np.ndarray:
    value = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(value)):
        raise FeatureError(token, field, "contains non-finite values")
    return value


def _ego_features(scene: Scene, sign: float) -> np.ndarray:
    ego, tok = scene.ego, scene.token
    hist = _finite(tok, "ego.history_poses", ego.history_poses).reshape(4, 3)
    vel = _finite(tok, "ego.history_velocities", ego.history_velocities).reshape(4, 2)
    acc = _finite(tok, "ego.history_accelerations", ego.history_accelerations).reshape(4, 2)
    flip = np.array([1.0, sign])
    return np.concatenate(
        [
            (hist[:, :2] * flip).ravel() / 10.0,
            hist[:, 2] * sign,
            (vel * flip).ravel() / 10.0,
            (acc * flip).ravel() / 4.0,
            np.asarray(ego.history_valid, dtype=np.float64).reshape(4),
            [np.hypot(*vel[-1]) / 10.0],
        ]
    )


def _agent_features(scene: Scene, cfg: FeatureConfig, sign: float) -> tuple[np.ndarray, np.ndarray]:
    out = np.zeros((cfg.num_agents, AGENT_DIM))
    mask = np.zeros(cfg.num_agents, dtype=bool)
    agents = scene.agents
    if len(agents) == 0:
        return out, mask
    valid = np.asarray(agents.valid)[:, AGENT_T0_INDEX]
    pose = np.asarray(agents.poses, dtype=np.float64)[:, AGENT_T0_INDEX]
    vel = np.asarray(agents.velocities, dtype=np.float64)[:, AGENT_T0_INDEX]
    sizes = np.asarray(agents.sizes, dtype=np.float64)
    dist = np.hypot(pose[:, 0], pose[:, 1])
    keep = valid & ~(dist > cfg.radius)  # NaN positions are kept, so they raise below
    if keep.any():
        _finite(scene.token, "agents.poses", pose[keep])
        _finite(scene.token, "agents.velocities", vel[keep])
        _finite(scene.token, "agents.sizes", sizes[keep])
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(dist[idx], kind="stable")][: cfg.num_agents]
    n = len(idx)
    types = np.array([OBJECT_TYPES.index(str(t)) if str(t) in OBJECT_TYPES else len(OBJECT_TYPES) - 1 for t in agents.types[idx]], dtype=np.int64)
    out[:n, 0] = pose[idx, 0] / POS_SCALE
    out[:n, 1] = sign * pose[idx, 1] / POS_SCALE
    out[:n, 2] = np.cos(pose[idx, 2])
    out[:n, 3] = sign * np.sin(pose[idx, 2])
    out[:n, 4] = vel[idx, 0] / 10.0
    out[:n, 5] = sign * vel[idx, 1] / 10.0
    out[:n, 6] = sizes[idx, 0] / 5.0
    out[:n, 7] = sizes[idx, 1] / 5.0
    out[:n, 8] = dist[idx] / POS_SCALE
    out[np.arange(n), 9 + types] = 1.0
    mask[:n] = True
    return out, mask


def _resample(line: np.ndarray, piece: float, points: int) -> list[np.ndarray]:
    """Cuts an (n, 2) polyline into arc-length pieces of ``piece`` metres, each resampled to (points, 2)."""
    seg = np.hypot(*np.diff(line, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    if total < 1e-6:
        return [np.repeat(line[:1], points, axis=0)]
    num = max(1, int(np.ceil(total / piece - 1e-9)))
    starts = np.arange(num) * piece
    out = []
    for start in starts:
        q = np.linspace(start, min(start + piece, total), points)
        out.append(np.stack([np.interp(q, s, line[:, 0]), np.interp(q, s, line[:, 1])], axis=-1))
    return out


def _lane_features(scene: Scene, cfg: FeatureConfig, sign: float) -> tuple[np.ndarray, np.ndarray]:
    out = np.zeros((cfg.num_lanes, cfg.lane_dim))
    mask = np.zeros(cfg.num_lanes, dtype=bool)
    m = scene.map
    red_lanes = set()
    tl = scene.traffic_lights
    if len(tl.lane_ids):
        red_lanes = {str(l) for l, r in zip(tl.lane_ids, np.asarray(tl.is_red)[:, 0]) if r}
    pieces, meta = [], []
    for i in range(m.num_lanes):
        line = np.asarray(m.lane_centerlines[i], dtype=np.float64)
        if len(line) < 2:
            continue
        _finite(scene.token, f"map.lane_centerlines[{i}]", line)
        for p in _resample(line, cfg.lane_piece_length, cfg.lane_points):
            pieces.append(p)
            meta.append((bool(m.lane_is_intersection[i]), str(m.lane_ids[i]) in red_lanes))
    if not pieces:
        return out, mask
    arr = np.stack(pieces)  # (L, P, 2)
    dist = np.hypot(arr[..., 0], arr[..., 1]).min(axis=1)
    idx = np.flatnonzero(dist <= cfg.radius)
    idx = idx[np.argsort(dist[idx], kind="stable")][: cfg.num_lanes]
    n = len(idx)
    sel = arr[idx].copy()
    sel[..., 1] *= sign
    direction = sel[:, -1] - sel[:, 0]
    norm = np.maximum(np.hypot(direction[:, 0], direction[:, 1]), 1e-6)
    p2 = 2 * cfg.lane_points
    out[:n, :p2] = sel.reshape(n, -1) / POS_SCALE
    out[:n, p2] = direction[:, 0] / norm
    out[:n, p2 + 1] = direction[:, 1] / norm
    out[:n, p2 + 2] = [meta[j][0] for j in idx]
    out[:n, p2 + 3] = [meta[j][1] for j in idx]
    out[:n, p2 + 4] = dist[idx] / POS_SCALE
    mask[:n] = True
    return out, mask


def scene_features(scene: Scene, cfg: FeatureConfig, mirror: bool = False, command: str | None = None) -> dict[str, np.ndarray]:
    """Encodes one scene (see the module docstring for shapes); ``command`` overrides the scene's own.

    Raises:
        FeatureError: a field with non-finite values or a bad shape.
    """
    sign = -1.0 if mirror else 1.0
    cmd = command_index(command) if command is not None else int(np.argmax(scene.ego.command))
    if mirror:
        cmd = _MIRROR_COMMAND.get(cmd, cmd)
    future = np.asarray(scene.ego.future_poses, dtype=np.float64)
    if future.shape != (NUM_FUTURE, 3):
        raise FeatureError(scene.token, "ego.future_poses", f"expected shape (8, 3), got {future.shape}")
    target = future * np.array([1.0, sign, sign])
    agents, agent_mask = _agent_features(scene, cfg, sign)
    lanes, lane_mask = _lane_features(scene, cfg, sign)
    return {
        "ego": _ego_features(scene, sign).astype(np.float32),
        "agents": agents.astype(np.float32),
        "agent_mask": agent_mask,
        "lanes": lanes.astype(np.float32),
        "lane_mask": lane_mask,
        "command": np.int64(cmd),
        "target": target.astype(np.float32),
    }


def stack_features(items: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stacks per-scene feature dicts into batched arrays with a leading (B,) axis."""
    return {key: np.stack([it[key] for it in items]) for key in items[0]}
