"""Source adapters by name (the ``type`` of an ingest source), imported lazily."""

from __future__ import annotations

import importlib

from fte_pipeline.sources.base import SourceAdapter

#: adapter name -> "module:Class".
ADAPTERS: dict[str, str] = {
    "av2": "fte_pipeline.sources.av2:AV2SensorAdapter",
    "av2_motion": "fte_pipeline.sources.av2:AV2MotionForecastingAdapter",
    "scenarionet": "fte_pipeline.sources.scenarionet:ScenarioNetAdapter",
    "navsim": "fte_pipeline.sources.navsim:NavsimAdapter",
}


def adapter_names() -> list[str]:
    return list(ADAPTERS)


def get_adapter(name: str) -> SourceAdapter:
    """A new adapter instance for source type ``name``."""
    if name not in ADAPTERS:
        raise KeyError(f"unknown source type {name!r}; known: {', '.join(ADAPTERS)}")
    module, _, cls = ADAPTERS[name].partition(":")
    return getattr(importlib.import_module(module), cls)()
