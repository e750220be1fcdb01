"""OpenScene / NAVSIM log pickles and NAVSIM's scene windowing (spec navsim-openscene.md §2-3).

A log is ``navsim_logs/<split>/<log_name>.pkl``: a pickled list of 2 Hz frame dicts. It is read with
the restricted unpickler (:mod:`fte_pipeline.sources.safe_pickle`: builtins and numpy arrays only,
any other class is refused by name). :func:`select_windows` cuts windows exactly as navsim
``common/dataloader.py`` ``filter_scenes`` does: ``frames[i : i + num_frames]`` for ``i`` in steps of
``frame_interval`` (``None`` -> ``num_frames``), short tails dropped, windows whose current frame
(index ``num_history_frames - 1``) has no ``roadblock_ids`` dropped when ``has_route``, then the
token filter; the scene token is the current frame's ``token``. A :class:`SceneFilter` is read from
the YAML files NAVSIM ships (``navtrain.yaml`` ...), from a path or from ``$NAVSIM_DEVKIT_ROOT``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fte_pipeline.geometry.se2 import yaw_pyquaternion
from fte_pipeline.sources.base import SourceError
from fte_pipeline.sources.safe_pickle import load_pickle

#: where NAVSIM keeps its scene filters, relative to the devkit checkout.
FILTER_DIR = Path("navsim/planning/script/config/common/train_test_split/scene_filter")
#: frame keys the reader needs (``anns`` and ``cams`` are checked where used).
FRAME_KEYS = ("token", "timestamp", "log_name", "map_location", "roadblock_ids", "ego2global_translation",
              "ego2global_rotation", "ego_dynamic_state", "traffic_lights", "driving_command")


@dataclass(frozen=True)
class SceneFilter:
    """NAVSIM's ``SceneFilter`` fields (navsim ``common/dataclasses.py``); lists are tuples here."""

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None
    has_route: bool = True
    max_scenes: int | None = None
    log_names: tuple[str, ...] | None = None
    tokens: tuple[str, ...] | None = None

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def stride(self) -> int:
        return self.frame_interval if self.frame_interval is not None else self.num_frames


def resolve_filter_path(name: str) -> Path:
    """A scene-filter YAML: ``name`` if it is a file, else ``$NAVSIM_DEVKIT_ROOT/<FILTER_DIR>/<name>.yaml``."""
    path = Path(name).expanduser()
    if path.is_file():
        return path
    root = os.environ.get("NAVSIM_DEVKIT_ROOT", "")
    candidate = Path(root).expanduser() / FILTER_DIR / f"{name}.yaml" if root else None
    if candidate is not None and candidate.is_file():
        return candidate
    raise FileNotFoundError(
        f"scene filter {name!r}: not a file, and not found under $NAVSIM_DEVKIT_ROOT/{FILTER_DIR}"
        + ("" if root else " (NAVSIM_DEVKIT_ROOT is not set)")
    )


def load_scene_filter(path: str | Path) -> SceneFilter:
    """Reads a NAVSIM scene-filter YAML (Hydra keys ``_target_`` / ``_convert_`` and v2 synthetic keys ignored)."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise SourceError(path, f"cannot read scene filter ({exc})") from None
    if not isinstance(raw, dict):
        raise SourceError(path, "scene filter is not a mapping")
    kwargs: dict[str, Any] = {}
    for key in ("num_history_frames", "num_future_frames", "frame_interval", "max_scenes"):
        if raw.get(key) is not None:
            kwargs[key] = int(raw[key])
    if "has_route" in raw:
        kwargs["has_route"] = bool(raw["has_route"])
    for key in ("log_names", "tokens"):
        if raw.get(key) is not None:
            if not isinstance(raw[key], list):
                raise SourceError(path, f"{key} must be a list of strings", field=key)
            kwargs[key] = tuple(str(x) for x in raw[key])
    return SceneFilter(**kwargs)


def read_log(path: str | Path) -> list[dict]:
    """The frame dicts of one log pickle; raises :class:`SourceError` naming the file, frame token and key."""
    path = Path(path)
    frames = load_pickle(path)
    if not isinstance(frames, list):
        raise SourceError(path, f"expected a list of frame dicts, got {type(frames).__name__}")
    for k, frame in enumerate(frames):
        if not isinstance(frame, dict):
            raise SourceError(path, f"frame {k} is a {type(frame).__name__}, not a dict", field=f"frames[{k}]")
        missing = [key for key in FRAME_KEYS if key not in frame]
        if missing:
            raise SourceError(path, f"frame {k} lacks key(s) {missing}", scene=str(frame.get("token", "")) or None, field=missing[0])
    return frames


def select_windows(frames: list[dict], scene_filter: SceneFilter) -> list[tuple[int, str]]:
    """(start frame index, scene token) of every window NAVSIM keeps for this log, in order.

    Does not apply ``max_scenes`` (a limit over all logs) or ``log_names`` (a limit on files).
    """
    wanted = set(scene_filter.tokens) if scene_filter.tokens is not None else None
    current = scene_filter.num_history_frames - 1
    kept: dict[str, int] = {}
    for i in range(0, len(frames), scene_filter.stride):
        if len(frames[i : i + scene_filter.num_frames]) < scene_filter.num_frames:
            continue
        frame = frames[i + current]
        if scene_filter.has_route and len(frame["roadblock_ids"]) == 0:
            continue
        token = str(frame["token"])
        if wanted is not None and token not in wanted:
            continue
        if token not in kept:
            kept[token] = i
    return [(i, token) for token, i in kept.items()]


def ego_pose(frame: dict, path: Path) -> np.ndarray:
    """(3,) global rear-axle x, y, yaw of a frame (``ego2global_translation``, pyquaternion yaw of the w-first
    ``ego2global_rotation``)."""
    t = np.asarray(frame["ego2global_translation"], dtype=np.float64).reshape(-1)
    q = np.asarray(frame["ego2global_rotation"], dtype=np.float64).reshape(-1)
    if t.shape[0] < 2 or q.shape != (4,) or not (np.isfinite(t[:2]).all() and np.isfinite(q).all()) or not np.any(q):
        field = "ego2global_translation" if t.shape[0] < 2 or not np.isfinite(t[:2]).all() else "ego2global_rotation"
        raise SourceError(path, f"bad ego pose ({field} = {np.asarray(frame[field]).tolist()})", scene=str(frame["token"]), field=field)
    return np.array([t[0], t[1], float(yaw_pyquaternion(*q))])
