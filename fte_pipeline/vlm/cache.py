"""On-disk cache of VLM answers, one small JSON file per request key (see ``VLMRequest.cache_key``).

Layout: ``<dir>/<key[:2]>/<key>.json`` holding ``{"model", "text"}``. Files are written atomically, so
concurrent writers and killed runs never leave a torn entry; only successful answers are stored.
"""

from __future__ import annotations

import json
from pathlib import Path

from fte_pipeline.runner.atomic import atomic_write_json


class ResponseCache:
    """Get/put generated text by request key under ``directory`` (created on first write)."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)

    def _path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.json"

    def get(self, key: str) -> str | None:
        """The cached text, or None when absent or unreadable (an unreadable entry is treated as a miss)."""
        path = self._path(key)
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        text = entry.get("text") if isinstance(entry, dict) else None
        return text if isinstance(text, str) else None

    def put(self, key: str, text: str, model: str) -> None:
        atomic_write_json(self._path(key), {"model": model, "text": text})

    def count(self) -> int:
        """Number of stored answers."""
        return sum(1 for _ in self.directory.glob("*/*.json")) if self.directory.exists() else 0
