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
