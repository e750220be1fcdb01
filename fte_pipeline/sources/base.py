"""One interface for every source dataset (the ScenarioNet idea: one description, many converters).

A source adapter turns one raw log into a :class:`Recording`: the whole log in the source's
global (map / city) frame on a uniform 10 Hz grid. :mod:`fte_pipeline.sources.windowing` then
cuts NAVSIM-style windows (1.5 s history, 5 s future) out of recordings and expresses each in
the ego rear-axle frame at its t0, producing canonical :class:`~fte_pipeline.scene.datatypes.Scene`
objects. Adapters never build scenes themselves.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator

import numpy as np

from fte_pipeline.scene.datatypes import Camera, MapData

if TYPE_CHECKING:
    from fte_pipeline.sources.store_mirror import Listing, SourceMirror


class SourceError(ValueError):
    """Bad input in a source file; the message names the file (and scene / field when known)."""

    def __init__(self, source: str | Path, message: str, scene: str | None = None, field: str | None = None):
        self.source, self.scene, self.field, self.detail = str(source), scene, field, message
        where = str(source) + (f" scene={scene}" if scene else "") + (f" field={field}" if field else "")
        super().__init__(f"{where}: {message}")


@dataclass
class Recording:
    """One log in the source's global frame on a uniform 10 Hz grid (T steps).

    Attributes:
        log_id: source log / scenario id.
        source: dataset name ("av2", "nuscenes", "waymo", "nuplan", ...).
        map_location: city / map name.
        license: data license string.
        origin_file: the raw file or folder this came from (for error messages and manifests).
        timestamps_us: (T,) int64, uniform 0.1 s spacing.
        ego_poses: (T, 3) global rear-axle x, y, heading.
        ego_velocities: (T, 2) rear-axle velocity in the ego body frame, m/s.
        ego_accelerations: (T, 2) acceleration in the ego body frame, m/s^2.
        ego_size: (3,) length, width, height in metres.
        track_ids: (N,) str.
        track_types: (N,) str, one of ``OBJECT_TYPES``.
        track_sizes: (N, 3) length, width, height (first valid sighting).
        track_poses: (N, T, 3) global box-centre x, y, heading.
        track_velocities: (N, T, 2) global-frame velocity, m/s.
        track_valid: (N, T) bool.
        map: the log's map in the global frame (uncropped); windowing crops it per scene.
        route_lane_ids: lanes of a real planned route (global for the log), or None when the source has none.
        commands: (T, 4) int8 one-hot driving commands given by the source, or None.
        cameras: step index -> front camera frame at that step.
        traffic_light_lane_ids / traffic_light_red: (L,) str and (L, T) bool, or empty.
    """

    log_id: str
    source: str
    map_location: str
    license: str
    origin_file: str
    timestamps_us: np.ndarray
    ego_poses: np.ndarray
    ego_velocities: np.ndarray
    ego_accelerations: np.ndarray
    ego_size: np.ndarray
    track_ids: np.ndarray
    track_types: np.ndarray
    track_sizes: np.ndarray
    track_poses: np.ndarray
    track_velocities: np.ndarray
    track_valid: np.ndarray
    map: MapData
    route_lane_ids: np.ndarray | None = None
    commands: np.ndarray | None = None
    cameras: dict[int, Camera] = field(default_factory=dict)
    traffic_light_lane_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    traffic_light_red: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))

    @property
    def num_steps(self) -> int:
        return len(self.timestamps_us)


class SourceAdapter(ABC):
    """Converts one source dataset's raw logs into :class:`Recording` objects."""

    #: dataset name used in scene provenance and in the ingest config.
    name: str = ""

    @abstractmethod
    def discover(self, root: Path) -> list[Path]:
        """The raw log items (files or folders) below ``root``, sorted, one per recording."""

    @abstractmethod
    def load(self, item: Path) -> Recording:
        """Reads one raw item; raises :class:`SourceError` naming the file on bad input."""

    def discover_keys(self, keys: list[str], read: Callable[[str], bytes]) -> list[str]:
        """:meth:`discover` on an object store: the items among ``keys`` (every object below the root, relative to it).

        ``read(key)`` gives an object's bytes (for index files); returns item keys relative to the root, in the order
        :meth:`discover` gives the same tree. Sources that cannot be listed this way raise NotImplementedError.
        """
        raise NotImplementedError(f"source {self.name!r} cannot read its logs from an object store")

    def item_objects(self, item: str, mirror: SourceMirror) -> Listing:
        """The objects (bucket-relative keys) that :meth:`build_scenes` reads for item key ``item``: by default the
        item's own object or every object below it. Listed through ``mirror``, not downloaded."""
        return mirror.files_below(item)

    def configure(self, config: Any) -> None:
        """Receives the ingest stage's config before ``discover`` / ``build_scenes`` (no options by default)."""

    def build_scenes(self, item: Path, config: Any) -> tuple[list, list]:
        """(scenes, failures) of one raw item: :meth:`load` then windowing with ``config`` (a ``WindowConfig``).

        Sources whose own tooling defines the windows (NAVSIM) override this; raises :class:`SourceError`.
        """
        from fte_pipeline.sources.windowing import cut_windows

        return cut_windows(self.load(item), config)

    def load_all(self, items: list[Path]) -> Iterator[Recording | SourceError]:
        for item in items:
            try:
                yield self.load(item)
            except SourceError as exc:
                yield exc
