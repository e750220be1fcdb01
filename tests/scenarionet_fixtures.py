"""ScenarioNet-format fixtures built from the bundled nuScenes scenarios (no third-party files are added).

``write_v12_dataset``: a scenario re-written the way current ScenarioNet / MetaDrive (format v1.2)
write it: ``metadata.number_summary`` with ``defaultdict(int)`` counters, a non-``sd_*`` file name, a
merged-dataset layout (``dataset_summary.pkl`` / ``dataset_mapping.pkl`` at the top pointing to a
nested worker folder with its own index files). ``with_nan_ego``: the same scenario with NaN ego
positions at chosen steps. The fixtures are written with plain ``pickle`` (we write them, the
pipeline reads them with the restricted unpickler).
"""

from __future__ import annotations

import copy
import pickle
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from fte_pipeline.sources.safe_pickle import load_pickle

REPO = Path(__file__).resolve().parents[1]
SAMPLE_SCENARIO = REPO / "data/sample/nuscenes/scenarionet/sd_nuscenes_v1.0-mini_scene-1077.pkl"


def sample_scenario() -> dict[str, Any]:
    """The bundled nuScenes scene-1077 scenario dict (global map coordinates)."""
    return load_pickle(SAMPLE_SCENARIO)


def v12_summary(scenario: dict[str, Any]) -> dict[str, Any]:
    """``metadata.number_summary`` as MetaDrive's ``ScenarioDescription.get_number_summary`` builds it."""
    moving: defaultdict[str, int] = defaultdict(int)
    each: defaultdict[str, int] = defaultdict(int)
    for track in scenario["tracks"].values():
        each[track["type"]] += 1
        pos = np.asarray(track["state"]["position"])[:, :2]
        valid = np.asarray(track["state"]["valid"]) > 0
        if valid.sum() > 1 and np.linalg.norm(pos[valid][-1] - pos[valid][0]) > 1.0:
            moving[track["type"]] += 1
    return {
        "num_objects": len(scenario["tracks"]),
        "object_types": set(each),
        "num_objects_each_type": dict(each),
        "num_moving_objects": sum(moving.values()),
        "num_moving_objects_each_type": moving,
        "num_traffic_lights": len(scenario.get("dynamic_map_states", {})),
        "num_map_features": len(scenario["map_features"]),
    }


def write_v12_dataset(root: Path, scenario: dict[str, Any] | None = None, name: str = "scenario_1077.pkl") -> Path:
    """Writes a merged ScenarioNet v1.2 dataset below ``root``; returns the scenario file's path."""
    scenario = copy.deepcopy(scenario if scenario is not None else sample_scenario())
    scenario["version"] = "v1.2"
    scenario["metadata"]["number_summary"] = v12_summary(scenario)
    worker = root / "merged_0"
    worker.mkdir(parents=True, exist_ok=True)
    path = worker / name
    path.write_bytes(pickle.dumps(scenario, protocol=4))
    summary = {name: copy.deepcopy(scenario["metadata"])}
    for folder, sub in ((worker, ""), (root, "merged_0")):
        (folder / "dataset_summary.pkl").write_bytes(pickle.dumps(summary, protocol=4))
        (folder / "dataset_mapping.pkl").write_bytes(pickle.dumps({name: sub}, protocol=4))
    return path


def with_nan_ego(scenario: dict[str, Any], steps: list[int]) -> dict[str, Any]:
    """A copy of ``scenario`` whose ego (``sdc_id`` track) position is NaN at ``steps``."""
    out = copy.deepcopy(scenario)
    sdc = out["metadata"]["sdc_id"]
    position = np.array(out["tracks"][sdc]["state"]["position"], dtype=np.float64)
    position[steps] = np.nan
    out["tracks"][sdc]["state"]["position"] = position
    return out


def truncated(scenario: dict[str, Any], steps: int) -> dict[str, Any]:
    """A copy of ``scenario`` cut to its first ``steps`` steps (tracks, timestamps, traffic lights)."""
    out = copy.deepcopy(scenario)
    out["length"] = steps
    for track in out["tracks"].values():
        track["state"] = {k: np.asarray(v)[:steps] for k, v in track["state"].items()}
    for light in out.get("dynamic_map_states", {}).values():
        light["state"] = {k: list(v)[:steps] for k, v in light["state"].items()}
    meta = out["metadata"]
    if meta.get("ts") is not None:
        meta["ts"] = np.asarray(meta["ts"])[:steps]
    return out


def waymo_shaped(scenario: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``scenario`` shaped like a Waymo conversion: lanes carry per-point ``width`` instead of a polygon.

    Every lane polygon is replaced by ScenarioNet's Waymo lane ``width`` (n, 2) (left, right half widths per
    centerline point), here the polygon's mean half width; ``metadata.dataset`` becomes ``waymo``. With no
    drivable-area raster the drivable area is then the union of the lane shapes, with the seams of real lane
    geometry where consecutive lane segments meet at an angle.
    """
    out = copy.deepcopy(scenario)
    out["metadata"]["dataset"] = "waymo"
    for feature in out["map_features"].values():
        if str(feature.get("type", "")).startswith("LANE_") and feature.get("polygon") is not None:
            ring = np.asarray(feature.pop("polygon"), dtype=np.float64)[:, :2]
            line = np.asarray(feature["polyline"], dtype=np.float64)[:, :2]
            length = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
            x, y = ring[:, 0], ring[:, 1]
            area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
            half = float(np.clip(area / (2.0 * length), 1.0, 3.0)) if length > 1.0 else 1.75
            feature["width"] = np.full((len(line), 2), half, dtype=np.float32)
    return out


def seamed_bend_scenario(
    num_segments: int = 6, radius: float = 30.0, turn: float = np.pi / 2, half_width: float = 1.6, gap: float = 0.3
) -> dict[str, Any]:
    """A Waymo-shaped ScenarioNet scenario: a road bending left, made of straight lane segments (chords of the arc).

    Like a Waymo conversion it has no drivable-area polygon and lanes without polygons (``width`` per point),
    so the drivable area is the union of lane shapes, with the two seams such unions have: each lane shape
    ends square to its own segment, leaving a wedge on the outside of every joint (``turn / num_segments``),
    and every segment starts ``gap`` metres after its predecessor ends (polylines that do not quite touch), a
    crack across the whole lane. The ego (2.1 m wide, box centre positions) drives the joined centerline at
    7 m/s for 12 s, starting on a straight approach.
    """
    approach = np.array([[-60.0, -radius], [0.0, -radius]])
    angles = np.linspace(-np.pi / 2, -np.pi / 2 + turn, num_segments + 1)
    arc = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    exit_dir = np.array([np.cos(angles[-1] + np.pi / 2), np.sin(angles[-1] + np.pi / 2)])
    leave = np.stack([arc[-1], arc[-1] + 60.0 * exit_dir])
    pieces = [approach.copy()] + [arc[i : i + 2].copy() for i in range(num_segments)] + [leave.copy()]
    for piece in pieces[1:]:
        direction = (piece[1] - piece[0]) / np.linalg.norm(piece[1] - piece[0])
        piece[0] = piece[0] + gap * direction
    features: dict[str, Any] = {}
    for i, piece in enumerate(pieces):
        features[str(100 + i)] = {
            "type": "LANE_SURFACE_STREET",
            "polyline": np.concatenate([piece, np.zeros((2, 1))], axis=1),
            "width": np.full((2, 2), half_width, dtype=np.float32),
            "entry_lanes": [str(99 + i)] if i > 0 else [],
            "exit_lanes": [str(101 + i)] if i < len(pieces) - 1 else [],
        }
    path = np.concatenate([approach[:1], arc, leave[1:]])  # the ego drives the seamless centerline
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    steps = 121
    dist = 20.0 + 7.0 * np.arange(steps) * 0.1
    x, y = np.interp(dist, s, path[:, 0]), np.interp(dist, s, path[:, 1])
    heading = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    ego = {
        "type": "VEHICLE",
        "state": {
            "position": np.stack([x, y, np.zeros(steps)], axis=1),
            "heading": heading,
            "velocity": np.stack([np.gradient(x) / 0.1, np.gradient(y) / 0.1], axis=1),
            "length": np.full((steps, 1), 4.8), "width": np.full((steps, 1), 2.1), "height": np.full((steps, 1), 1.7),
            "valid": np.ones(steps, dtype=bool),
        },
        "metadata": {"type": "VEHICLE"},
    }
    return {
        "id": "seamed_bend", "version": "v1.2", "length": steps,
        "metadata": {"dataset": "waymo", "map": "synthetic", "sdc_id": "ego", "ts": np.arange(steps) * 0.1, "sample_rate": 0.1},
        "tracks": {"ego": ego}, "map_features": features, "dynamic_map_states": {},
    }
