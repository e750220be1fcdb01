"""Persistent per-scene scorer cache (the role of NAVSIM's metric cache), written by the ``score`` stage.

One ``.npz`` per scene in ``runs/<run>/score/cache/`` holds everything :func:`scoring.api.score_columns`
builds per scene before it sees a candidate: the :class:`~fte_pipeline.scoring.context.SceneContext` (map
indices, v1.1 / HEAD observations, PDM-Closed forecast, history, speed limit) and the raw metrics of the
baseline rollouts (both PDM-Closed references and the human GT). Arrays are stored flat under
``/``-joined field paths (``drivable/edges``, ``red_lights/indices/0/bbox``, ``baseline/human/nc``); no pickle
(object arrays are stored as unicode and restored). Every file carries a key (cache format, package version,
hash of the scorer config); a file whose key differs from the reader's is stale: it is ignored and rebuilt,
never used. Loading is lazy (one file per token, on first request) and the loaded structures are the ones
the scorer would build, so scores are bit-identical.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import typing
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from fte_pipeline import __version__
from fte_pipeline.runner.atomic import atomic_write_bytes
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import SceneContext

CACHE_FORMAT = 1
_KEY = "__key__"
_OBJECT = "@object"  # suffix of an object (str) array stored as unicode
_LEN = "@len"  # suffix of a list's length


def cache_key(config: ScorerConfig) -> str:
    """Cache format, package version and a hash of every scorer option that changes scores (not cache sizes)."""
    options = {k: v for k, v in dataclasses.asdict(config).items() if k != "pdm_cache_size"}
    digest = hashlib.sha256(json.dumps(options, sort_keys=True, default=list).encode()).hexdigest()[:16]
    return f"format={CACHE_FORMAT};fte_pipeline={__version__};scorer={digest}"


def cache_path(folder: str | Path, token: str) -> Path:
    """The cache file of ``token`` in ``folder`` (name from a hash: tokens may hold any character)."""
    return Path(folder) / f"{hashlib.sha256(token.encode()).hexdigest()[:32]}.npz"


def _flatten(prefix: str, value: Any, out: dict[str, np.ndarray]) -> None:
    if dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            _flatten(f"{prefix}{f.name}/", getattr(value, f.name), out)
    elif isinstance(value, list):
        out[prefix + _LEN] = np.asarray(len(value))
        for i, item in enumerate(value):
            _flatten(f"{prefix}{i}/", item, out)
    elif isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}{k}/", v, out)
    else:
        array = np.asarray(value)
        if array.dtype == object:
            out[prefix[:-1] + _OBJECT] = array.astype(str)
        else:
            out[prefix[:-1]] = array


def _restore(prefix: str, kind: Any, data: Any) -> Any:
    if dataclasses.is_dataclass(kind):
        hints = typing.get_type_hints(kind)
        return kind(**{f.name: _restore(f"{prefix}{f.name}/", hints[f.name], data) for f in dataclasses.fields(kind)})
    if typing.get_origin(kind) is list:
        (item,) = typing.get_args(kind)
        return [_restore(f"{prefix}{i}/", item, data) for i in range(int(data[prefix + _LEN]))]
    name = prefix[:-1]
    if name + _OBJECT in data:
        return data[name + _OBJECT].astype(object)
    array = data[name]
    if kind in (float, int, str, bool):
        return kind(array[()])
    return array


def save(folder: str | Path, ctx: SceneContext, baselines: dict[str, dict[str, float]], config: ScorerConfig) -> Path:
    """Writes ``ctx`` and the baseline raw metrics (``{"pdm_closed" | "pdm_closed_v1" | "human": {metric:
    value}}``) atomically to ``cache_path(folder, ctx.token)``."""
    arrays: dict[str, np.ndarray] = {_KEY: np.asarray(cache_key(config))}
    _flatten("ctx/", ctx, arrays)
    _flatten("baseline/", baselines, arrays)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:  # np.savez layout, fixed timestamps
        for name in sorted(arrays):
            with archive.open(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), "w") as member:
                np.lib.format.write_array(member, arrays[name], allow_pickle=False)
    return atomic_write_bytes(cache_path(folder, ctx.token), buffer.getvalue())


def is_current(folder: str | Path, token: str, config: ScorerConfig) -> bool:
    """Whether ``token`` has a cache file with this reader's key (reads only the key)."""
    try:
        with np.load(cache_path(folder, token), allow_pickle=False) as data:
            return _KEY in data.files and str(data[_KEY]) == cache_key(config)
    except (OSError, ValueError, KeyError):
        return False


def load(folder: str | Path, token: str, config: ScorerConfig) -> tuple[SceneContext, dict[str, dict[str, float]]] | None:
    """The cached (context, baselines) of ``token``; None when there is no file, it is unreadable, or its key
    (format / package version / scorer config) is not this reader's: stale entries are never used."""
    path = cache_path(folder, token)
    try:
        with np.load(path, allow_pickle=False) as data:
            if _KEY not in data.files or str(data[_KEY]) != cache_key(config):
                return None
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError, KeyError):
        return None
    ctx = _restore("ctx/", SceneContext, arrays)
    if ctx.token != token:
        return None
    baselines: dict[str, dict[str, float]] = {}
    for name, value in arrays.items():
        if name.startswith("baseline/"):
            _, ref, metric = name.split("/", 2)
            baselines.setdefault(ref, {})[metric] = float(value[()])
    return ctx, baselines
