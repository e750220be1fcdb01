"""Stage configuration: dataclass defaults, overlaid by ``stages/<name>.yaml``, a user YAML and CLI flags."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import typing
from pathlib import Path
from typing import Any

import yaml

PACKAGE_ROOT = Path(__file__).resolve().parents[1]


def stages_dir() -> Path:
    """Folder of per-stage default YAMLs: ``$FTE_STAGES_DIR``, the repo's ``stages/``, or the packaged copy."""
    env = os.environ.get("FTE_STAGES_DIR")
    if env:
        return Path(env)
    repo = PACKAGE_ROOT.parent / "stages"
    return repo if repo.is_dir() else PACKAGE_ROOT / "resources" / "stages"


def stage_defaults_file(stage: str) -> Path:
    return stages_dir() / f"{stage}.yaml"


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if value is None:
        return None
    if origin in (list, tuple):
        (item_tp,) = typing.get_args(tp)[:1] or (Any,)
        items = value if isinstance(value, (list, tuple)) else [value]
        out = [_coerce(v, item_tp, where) for v in items]
        return tuple(out) if origin is tuple else out
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(value, args[0], where) if len(args) == 1 else value
    if tp is bool:
        if isinstance(value, str):
            if value.lower() in ("1", "true", "yes", "on"):
                return True
            if value.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(f"{where}: expected a boolean, got {value!r}")
        return bool(value)
    if tp in (int, float, str):
        try:
            return tp(value)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: expected {tp.__name__}, got {value!r}") from exc
    return value


def build_config(config_cls: type, stage: str, *layers: dict[str, Any] | None) -> Any:
    """Dataclass defaults <- stages/<stage>.yaml <- each layer in order (None layers are skipped).

    Unknown keys are an error naming the stage and key.
    """
    hints = typing.get_type_hints(config_cls)
    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    values: dict[str, Any] = {}
    defaults_file = stage_defaults_file(stage)
    sources: list[tuple[str, dict[str, Any] | None]] = []
    if defaults_file.exists():
        sources.append((str(defaults_file), yaml.safe_load(defaults_file.read_text()) or {}))
    sources.extend(("options", layer) for layer in layers)
    for where, layer in sources:
        for key, value in (layer or {}).items():
            name = key.replace("-", "_")
            if name not in fields:
                raise KeyError(f"{where}: stage {stage!r} has no option {key!r} (known: {sorted(fields)})")
            values[name] = _coerce(value, hints[name], f"{where}: {stage}.{key}")
    return config_cls(**values)


def config_hash(config: Any) -> str:
    data = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config
    blob = json.dumps(data, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def field_help(config_cls: type) -> dict[str, str]:
    return {f.name: f.metadata.get("help", "") for f in dataclasses.fields(config_cls)}
