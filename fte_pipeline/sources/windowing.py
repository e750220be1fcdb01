"""Recording -> canonical scenes: NAVSIM-style windows in the ego rear-axle frame at each t0.

Source-agnostic: every adapter produces a :class:`~fte_pipeline.sources.base.Recording` (global frame,
uniform 10 Hz) and :func:`cut_windows` does the rest:

* t0 every ``stride_s`` (0.5 s) wherever 1.5 s of history and 5 s of future exist (NAVSIM's
  4 history + 10 future frames at 2 Hz); optionally also at camera frames lacking the history
  (missing history frames are filled by constant-velocity extrapolation, ``history_valid`` False);
* ego history (4 at 2 Hz), velocity / acceleration, and the 8 GT future poses in the t0 frame;
* agents on the 66-step ``AGENT_TIMES`` grid, kept if within ``agent_radius`` of the ego at any
  window step (static object types get zero velocity, as in NAVSIM);
* the map cropped to ``map_radius`` around the ego and transformed; the route (given, or derived
  from the logged future) and the driving command (:mod:`fte_pipeline.sources.route`);
* traffic lights at 2 Hz for lanes in the crop, and the camera frame of the t0 step if any.

Per-scene problems (a non-finite ego pose, an agent with a bad size or pose) become
:class:`~fte_pipeline.runner.stage.Failure` records naming the file, the scene token and the field;
a bad agent is dropped and its scene kept, a bad ego drops the scene.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from fte_pipeline.geometry.se2 import to_local, vectors_to_local
from fte_pipeline.runner.stage import Failure
from fte_pipeline.scene.datatypes import (
    AGENT_DT,
    AGENT_T0_INDEX,
    COMMANDS,
    EGO_FUTURE_TIMES,
    EGO_HISTORY_TIMES,
    NUM_AGENT_STEPS,
    STATIC_TYPES,
    TRAFFIC_LIGHT_TIMES,
    Agents,
    EgoState,
    Scene,
    TrafficLights,
)
from fte_pipeline.sources.base import Recording, SourceError
from fte_pipeline.sources.map_ops import crop_map, transform_map
from fte_pipeline.sources.route import build_route, driving_command

HISTORY_STEPS = np.round(EGO_HISTORY_TIMES / AGENT_DT).astype(np.int64)  # -15, -10, -5, 0
FUTURE_STEPS = np.round(EGO_FUTURE_TIMES / AGENT_DT).astype(np.int64)  # 5 ... 40
AGENT_STEPS = np.arange(NUM_AGENT_STEPS, dtype=np.int64) - AGENT_T0_INDEX  # -15 ... 50
LIGHT_STEPS = np.round(TRAFFIC_LIGHT_TIMES / AGENT_DT).astype(np.int64)  # 0, 5, ..., 40
NUM_PAST = -int(AGENT_STEPS[0])
NUM_AHEAD = int(AGENT_STEPS[-1])


@dataclass
class WindowConfig:
    """How windows are cut (the ingest stage's options of the same names).

    Attributes:
        stride_s: seconds between consecutive t0 (a multiple of 0.1 s).
        map_radius: metres around the ego t0 position within which map objects are kept.
        agent_radius: metres; an object is kept if within this distance of the ego at any window step.
        camera_windows: also cut a window at every camera frame that lacks the full 1.5 s history.
        parts: split each log's windows into this many contiguous parts (ingest's ``parts_per_log``).
        part: which part (0 ... parts - 1) to build; see :func:`part_range`.
    """

    stride_s: float = 0.5
    map_radius: float = 100.0
    agent_radius: float = 60.0
    camera_windows: bool = True
    parts: int = 1
    part: int = 0


def part_range(num_windows: int, part: int, parts: int) -> range:
    """Indices ``w`` (in a log's window order) of part ``part`` of ``parts``: those with ``w * parts // num_windows == part``.

    Contiguous, and the parts 0 ... parts - 1 together cover ``range(num_windows)`` once, in order; a part
    is empty when the log has fewer windows than parts.
    """
    if not 0 <= part < parts:
        raise ValueError(f"window part {part} is not in 0 ... {parts - 1}")
    return range(-(-part * num_windows // parts), -(-(part + 1) * num_windows // parts))


def scene_token(source: str, log_id: str, timestamp_us: int) -> str:
    """16 hex chars: the start of sha256("{source}/{log_id}/{timestamp_us}")."""
    return hashlib.sha256(f"{source}/{log_id}/{int(timestamp_us)}".encode()).hexdigest()[:16]


def window_starts(num_steps: int, stride_s: float, camera_steps: list[int] | None = None) -> list[int]:
    """t0 step indices of a recording with ``num_steps`` 10 Hz steps.

    Regular windows: t0 = 15, 15 + stride, ... while t0 + 50 < num_steps. ``camera_steps`` adds
    t0 at those steps when they have the full 5 s future but not the full history.
    """
    stride = int(round(stride_s / AGENT_DT))
    if stride <= 0 or abs(stride * AGENT_DT - stride_s) > 1e-6:
        raise ValueError(f"stride_s={stride_s} must be a positive multiple of {AGENT_DT} s")
    starts = set(range(NUM_PAST, num_steps - NUM_AHEAD, stride))
    for c in camera_steps or []:
        if 0 <= c < NUM_PAST and c + NUM_AHEAD < num_steps:
            starts.add(int(c))
    return sorted(starts)


def _check_recording(rec: Recording) -> None:
    """Raises SourceError naming the field when the recording's arrays disagree in shape."""
    t, n = rec.num_steps, len(rec.track_ids)
    expected = {
        "ego_poses": (t, 3),
        "ego_velocities": (t, 2),
        "ego_accelerations": (t, 2),
        "ego_size": (3,),
        "track_types": (n,),
        "track_sizes": (n, 3),
        "track_poses": (n, t, 3),
        "track_velocities": (n, t, 2),
        "track_valid": (n, t),
    }
    for name, shape in expected.items():
        got = np.shape(getattr(rec, name))
        if got != shape:
            raise SourceError(rec.origin_file, f"shape {got}, expected {shape}", field=name)
    if rec.commands is not None and np.shape(rec.commands) != (t, len(COMMANDS)):
        raise SourceError(rec.origin_file, f"shape {np.shape(rec.commands)}, expected {(t, len(COMMANDS))}", field="commands")
    if t > 1:
        dt = np.diff(np.asarray(rec.timestamps_us, dtype=np.int64))
        if np.any(np.abs(dt - int(AGENT_DT * 1e6)) > 1000):
            raise SourceError(rec.origin_file, "timestamps are not a uniform 10 Hz grid", field="timestamps_us")


def _str_array(values) -> np.ndarray:
    out = np.empty(len(values), dtype=object)
    out[:] = [str(v) for v in values]
    return out


def _ego(rec: Recording, t0: int, token: str) -> tuple[EgoState, np.ndarray]:
    """The ego state of window t0 and its (51, 3) local path t0 ... t0 + 5 s (for route matching).

    Raises SourceError when an ego pose / velocity / acceleration of any recorded window step is non-finite.
    """
    origin = rec.ego_poses[t0]
    hist = t0 + HISTORY_STEPS
    hist_valid = hist >= 0
    window = t0 + AGENT_STEPS
    used = window[window >= 0]  # the ego must be known at every recorded step of the window
    for name in ("ego_poses", "ego_velocities", "ego_accelerations"):
        arr = getattr(rec, name)[used]
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            step = int(used[np.argmax(bad)])
            raise SourceError(
                rec.origin_file, f"non-finite value at step {step} (t={(step - t0) * AGENT_DT:+.1f} s from t0)", scene=token, field=name
            )
    v0 = rec.ego_velocities[t0]
    safe = np.maximum(hist, 0)
    hist_local = to_local(rec.ego_poses[safe], origin)
    extrapolated = np.stack([v0[0] * EGO_HISTORY_TIMES, v0[1] * EGO_HISTORY_TIMES, np.zeros(len(hist))], axis=1)
    hist_local = np.where(hist_valid[:, None], hist_local, extrapolated)
    hist_local[-1] = 0.0
    hist_vel = np.where(hist_valid[:, None], rec.ego_velocities[safe], v0)
    hist_acc = np.where(hist_valid[:, None], rec.ego_accelerations[safe], 0.0)
    path = to_local(rec.ego_poses[t0 : t0 + NUM_AHEAD + 1], origin)
    ego = EgoState(
        history_poses=hist_local,
        history_velocities=np.asarray(hist_vel, dtype=np.float64),
        history_accelerations=np.asarray(hist_acc, dtype=np.float64),
        future_poses=to_local(rec.ego_poses[t0 + FUTURE_STEPS], origin),
        size=np.asarray(rec.ego_size, dtype=np.float64),
        command=np.zeros(len(COMMANDS), dtype=np.int8),
        command_source="gt_future",
        global_pose=np.asarray(origin, dtype=np.float64).copy(),
        history_valid=hist_valid.copy(),
    )
    return ego, path


def _agents(rec: Recording, t0: int, radius: float, token: str) -> tuple[Agents, list[Failure]]:
    """Objects within ``radius`` of the ego at any window step, on the 66-step grid in the t0 frame."""
    steps = t0 + AGENT_STEPS
    inside = (steps >= 0) & (steps < rec.num_steps)
    safe = np.clip(steps, 0, rec.num_steps - 1)
    n = len(rec.track_ids)
    if n == 0:
        return Agents.empty(), []
    valid = rec.track_valid[:, safe] & inside[None]
    xy = rec.track_poses[:, safe, :2]
    with np.errstate(invalid="ignore"):
        dist = np.linalg.norm(xy - rec.ego_poses[safe, :2][None], axis=-1)
    near = (valid & (dist <= radius)).any(axis=1)
    failures = []
    finite_pose = np.where(valid[..., None], np.isfinite(rec.track_poses[:, safe]), True).all(axis=(1, 2))
    good_size = np.isfinite(rec.track_sizes).all(axis=1) & (rec.track_sizes > 0).all(axis=1)
    for k in np.flatnonzero(near & ~(finite_pose & good_size)):
        tid = str(rec.track_ids[k])
        if not good_size[k]:
            failures.append(Failure(rec.origin_file, f"agent {tid} dropped: size {rec.track_sizes[k].tolist()} is not positive and finite", token, "agents.sizes"))
        else:
            failures.append(Failure(rec.origin_file, f"agent {tid} dropped: non-finite pose at an observed step", token, "agents.poses"))
    keep = np.flatnonzero(near & finite_pose & good_size)
    origin = rec.ego_poses[t0]
    valid_k = valid[keep]
    poses = to_local(rec.track_poses[keep][:, safe], origin)
    poses = np.where(valid_k[..., None], poses, 0.0)
    vel = vectors_to_local(rec.track_velocities[keep][:, safe], float(origin[2]))
    types = _str_array(rec.track_types[keep])
    static = np.isin(types.astype(str), STATIC_TYPES)
    vel = np.where(valid_k[..., None] & ~static[:, None, None] & np.isfinite(vel), vel, 0.0)
    agents = Agents(
        ids=_str_array(rec.track_ids[keep]),
        types=types,
        sizes=np.asarray(rec.track_sizes[keep], dtype=np.float64),
        poses=poses,
        velocities=vel,
        valid=valid_k.copy(),
    )
    return agents, failures


def _traffic_lights(rec: Recording, t0: int, lane_ids: np.ndarray) -> TrafficLights:
    if len(rec.traffic_light_lane_ids) == 0:
        return TrafficLights.empty()
    in_crop = np.isin(np.asarray(rec.traffic_light_lane_ids, dtype=str), np.asarray(lane_ids, dtype=str))
    return TrafficLights(
        lane_ids=_str_array(np.asarray(rec.traffic_light_lane_ids)[in_crop]),
        is_red=np.asarray(rec.traffic_light_red, dtype=bool)[in_crop][:, t0 + LIGHT_STEPS],
    )


def build_scene(rec: Recording, t0: int, config: WindowConfig) -> tuple[Scene, list[Failure]]:
    """The scene with current frame ``t0`` (a step index of ``rec``) and its dropped-agent failures.

    Raises:
        SourceError: naming the file, scene token and field when the window is unusable (non-finite ego).
    """
    timestamp = int(rec.timestamps_us[t0])
    token = scene_token(rec.source, rec.log_id, timestamp)
    ego, path = _ego(rec, t0, token)
    agents, failures = _agents(rec, t0, config.agent_radius, token)
    local_map = transform_map(crop_map(rec.map, ego.global_pose[:2], config.map_radius), ego.global_pose)
    route = build_route(local_map, path, rec.route_lane_ids)
    if rec.commands is not None:
        ego.command = np.asarray(rec.commands[t0], dtype=np.int8).copy()
        ego.command_source = "log"
    else:
        ego.command = driving_command(route.centerline)
        ego.command_source = "route" if route.source == "map" else "gt_future"
    scene = Scene(
        token=token,
        log_id=rec.log_id,
        source=rec.source,
        map_location=rec.map_location,
        timestamp_us=timestamp,
        license=rec.license,
        ego=ego,
        agents=agents,
        map=local_map,
        route=route,
        traffic_lights=_traffic_lights(rec, t0, local_map.lane_ids),
        camera=rec.cameras.get(t0),
    )
    return scene, failures


def cut_windows(rec: Recording, config: WindowConfig | None = None) -> tuple[list[Scene], list[Failure]]:
    """The scenes of a recording (in time order; only part ``config.part`` of its windows) and the per-scene failures.

    A window that cannot be built is skipped with a ``Failure`` naming ``rec.origin_file``, the scene
    token and the field; the other windows go on. Raises ``SourceError`` only for a malformed recording.
    """
    config = config or WindowConfig()
    _check_recording(rec)
    camera_steps = sorted(rec.cameras) if config.camera_windows else []
    scenes, failures = [], []
    starts = window_starts(rec.num_steps, config.stride_s, camera_steps)
    for w in part_range(len(starts), config.part, config.parts):
        t0 = starts[w]
        try:
            scene, dropped = build_scene(rec, t0, config)
        except SourceError as exc:
            failures.append(Failure(exc.source, exc.detail, exc.scene, exc.field))
            continue
        scenes.append(scene)
        failures.extend(dropped)
    return scenes, failures
