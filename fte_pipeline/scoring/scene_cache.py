"""Persistent per-scene scorer cache (the role of NAVSIM's metric cache), written by the ``score`` stage.

One file per scene in ``runs/<run>/score/cache/`` holds everything :func:`scoring.api.score_columns`
builds per scene before it sees a candidate: the :class:`~fte_pipeline.scoring.context.SceneContext` (map
indices, v1.1 / HEAD observations, PDM-Closed forecast, history, speed limit) and the raw metrics of the
baseline rollouts (both PDM-Closed references and the human GT). Arrays are stored flat under
``/``-joined field paths (``drivable/edges``, ``red_lights/indices/0/bbox``, ``baseline/human/nc``) as raw
bytes after a JSON header of names, dtypes, shapes and offsets; no pickle (object arrays are stored as unicode
and restored); same entry, same bytes. Every file carries a key (cache format, package version,
hash of the scorer config); a file whose key differs from the reader's is stale: it is ignored and rebuilt,
never used. Loading is lazy (one file per token, on first request, memory-mapped copy-on-write: zero-copy
views whose pages are read on first touch and shared by every process reading the file) and the loaded
structures are the ones the scorer would build, so scores are bit-identical.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import mmap
import typing
from pathlib import Path
from typing import Any

import numpy as np

from fte_pipeline import __version__
from fte_pipeline.runner.atomic import atomic_write_bytes
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.context import SceneContext

CACHE_FORMAT = 2
_MAGIC = b"FTE-SCENE-CACHE\n"
_OBJECT = "@object"  # suffix of an object (str) array stored as unicode
_LEN = "@len"  # suffix of a list's length


def cache_key(config: ScorerConfig) -> str:
    """Cache format, package version and a hash of every scorer option that changes scores (not cache sizes)."""
    return f"format={CACHE_FORMAT};fte_pipeline={__version__};scorer={_config_digest(config)}"


@functools.lru_cache(maxsize=16)  # every load checks the key: hash each config once
def _config_digest(config: ScorerConfig) -> str:
    options = {k: v for k, v in dataclasses.asdict(config).items() if k != "pdm_cache_size"}
    return hashlib.sha256(json.dumps(options, sort_keys=True, default=list).encode()).hexdigest()[:16]


def cache_path(folder: str | Path, token: str) -> Path:
    """The cache file of ``token`` in ``folder`` (name from a hash: tokens may hold any character)."""
    return Path(folder) / f"{hashlib.sha256(token.encode()).hexdigest()[:32]}.scene"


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


@functools.cache
def _hints(kind: type) -> dict[str, Any]:
    return typing.get_type_hints(kind)


def _restore(prefix: str, kind: Any, data: Any) -> Any:
    if dataclasses.is_dataclass(kind):
        hints = _hints(kind)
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


def _header(path: Path) -> tuple[dict, int] | None:
    """(JSON header, data offset) of a cache file; None when it is not one."""
    with open(path, "rb") as fh:
        if fh.read(len(_MAGIC)) != _MAGIC:
            return None
        size = int.from_bytes(fh.read(8), "little")
        header = json.loads(fh.read(size))
    return header, len(_MAGIC) + 8 + size


def save(folder: str | Path, ctx: SceneContext, baselines: dict[str, dict[str, float]], config: ScorerConfig) -> Path:
    """Writes ``ctx`` and the baseline raw metrics (``{"pdm_closed" | "pdm_closed_v1" | "human": {metric:
    value}}``) atomically to ``cache_path(folder, ctx.token)``: magic, header length (8 bytes LE), JSON header
    ``{"key", "arrays": [[name, dtype, shape, offset], ...]}``, then the raw arrays, each 64-byte aligned."""
    arrays: dict[str, np.ndarray] = {}
    _flatten("ctx/", ctx, arrays)
    _flatten("baseline/", baselines, arrays)
    items = [np.asarray(arrays[name], order="C") for name in sorted(arrays)]  # (not ascontiguousarray: 0-d stays 0-d)
    table, offset = [], 0
    for name, array in zip(sorted(arrays), items):
        table.append([name, array.dtype.str, list(array.shape), offset])
        offset += array.nbytes + (-array.nbytes % 64)
    header = json.dumps({"key": cache_key(config), "arrays": table}, separators=(",", ":")).encode()
    prefix = _MAGIC + len(header).to_bytes(8, "little") + header
    data = bytearray(len(prefix) + offset)  # zero-filled: the padding; each array copied once, into place
    data[: len(prefix)] = prefix
    for array, (_, _, _, at) in zip(items, table):
        if array.nbytes:
            np.frombuffer(data, np.uint8, array.nbytes, len(prefix) + at)[:] = array.reshape(-1).view(np.uint8)
    return atomic_write_bytes(cache_path(folder, ctx.token), data)


def is_current(folder: str | Path, token: str, config: ScorerConfig) -> bool:
    """Whether ``token`` has a cache file with this reader's key (reads only the header)."""
    try:
        found = _header(cache_path(folder, token))
    except (OSError, ValueError):
        return False
    return found is not None and found[0].get("key") == cache_key(config)


def load(folder: str | Path, token: str, config: ScorerConfig) -> tuple[SceneContext, dict[str, dict[str, float]]] | None:
    """The cached (context, baselines) of ``token``; None when there is no file, it is unreadable, or its key
    (format / package version / scorer config) is not this reader's: stale entries are never used."""
    path = cache_path(folder, token)
    try:
        found = _header(path)
        if found is None or found[0].get("key") != cache_key(config):
            return None
        with open(path, "rb") as fh:  # copy-on-write map: pages are read on first touch, shared between
            data = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_COPY)  # processes, private once written
        arrays = {name: np.frombuffer(data, np.dtype(dtype), math.prod(shape), found[1] + offset).reshape(shape)
                  for name, dtype, shape, offset in found[0]["arrays"]}
    except (OSError, ValueError, KeyError, TypeError):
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
