"""Where a scene's drivable area came from, read off the ids of its DRIVABLE_AREA polygons.

Source adapters name drivable-area polygons by origin: ``drivable_area_<k>`` (the nuScenes drivable-area
raster), ``lane_union_<k>`` (no drivable area in the source, e.g. Waymo via ScenarioNet: the union of the
lane polygons, cracks closed by ``sources.map_ops.union_rings``), ``drivable_<id>`` (the source map's own
polygons, AV2). A lane union is an approximation (shoulders, driveways and parking lots beside the lanes are
missing), so DAC measured on it is reported per provenance.
"""

from __future__ import annotations

from fte_pipeline.scene.datatypes import MapData, MapLayer

RASTER_PREFIX = "drivable_area_"
LANE_UNION_PREFIX = "lane_union_"
MAP_PREFIX = "drivable_"
#: provenance names, most specific prefix first.
PROVENANCES = (("raster", RASTER_PREFIX), ("lane_union", LANE_UNION_PREFIX), ("map", MAP_PREFIX))


def drivable_provenance(map_data: MapData) -> str:
    """"raster", "lane_union", "map", "other" (unrecognised ids), "mixed" or "none" (no drivable-area polygon)."""
    found = set()
    for area_id in map_data.area_ids[map_data.areas_of(MapLayer.DRIVABLE_AREA)]:
        found.add(next((name for name, prefix in PROVENANCES if str(area_id).startswith(prefix)), "other"))
    if not found:
        return "none"
    return found.pop() if len(found) == 1 else "mixed"
