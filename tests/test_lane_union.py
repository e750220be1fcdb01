"""Lane-union drivable areas (sources without a drivable-area polygon, e.g. Waymo via ScenarioNet) without cracks.

Before: the union of the lane shapes kept the thin seams where lane segments meet (a crack across the lane
where polylines do not quite touch, a wedge outside every angled joint), and the logged GT failed DAC on them.
After: a morphological closing (``map_ops.union_rings``, radius ``CRACK_CLOSING_RADIUS``) fills gaps narrower
than 1 m, and the score manifest reports the human DAC per source and drivable-area provenance.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import shapely

from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.datatypes import MapLayer
from fte_pipeline.scene.provenance import drivable_provenance
from fte_pipeline.sources import scenarionet
from fte_pipeline.sources.map_ops import CRACK_CLOSING_RADIUS, union_rings
from fte_pipeline.sources.scenarionet import ScenarioNetAdapter
from scenarionet_fixtures import sample_scenario, seamed_bend_scenario, waymo_shaped

PLUGIN = {"planner": "planner_fixtures:StraightLinePlanner", "checkpoint": "6.0", "k": 4, "k_inter": 2, "sampler": "ddim"}


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _area(rings) -> shapely.Geometry:
    return shapely.union_all([shapely.Polygon(shell, holes) for shell, holes in rings])


def test_closing_fills_seams_and_keeps_real_gaps_holes_and_corners():
    lanes = [_rect(0, 10, 0, 3.5), _rect(10.3, 20, 0, 3.5)]  # a 0.3 m crack across the lane
    assert len(union_rings(lanes)) == 2
    (closed,) = union_rings(lanes, CRACK_CLOSING_RADIUS)
    closed_area = _area([closed])
    assert closed_area.area == pytest.approx(20 * 3.5, abs=1e-6)  # exactly the crack was added
    assert shapely.equals(shapely.envelope(closed_area), closed_area)  # square corners stay square
    # a 3 m median between two roads and a 4 m x 4 m island stay
    assert len(union_rings([_rect(0, 20, 0, 3.5), _rect(0, 20, 6.5, 10)], CRACK_CLOSING_RADIUS)) == 2
    ring_road = [_rect(0, 12, 0, 4), _rect(0, 12, 8, 12), _rect(0, 4, 0, 12), _rect(8, 12, 0, 12)]
    ((_, holes),) = union_rings(ring_road, CRACK_CLOSING_RADIUS)
    assert len(holes) == 1 and shapely.Polygon(holes[0]).area == pytest.approx(16.0, abs=1e-6)
    # deterministic, canonical output
    again = union_rings(lanes[::-1], CRACK_CLOSING_RADIUS)
    np.testing.assert_array_equal(closed[0], again[0][0])


def test_real_lane_seams_are_closed_without_growing_the_road(tmp_path):
    """scene-1077's lanes as a Waymo conversion stores them (per-point widths, no polygons, no raster)."""
    path = tmp_path / "waymo_shaped.pkl"
    path.write_bytes(pickle.dumps(waymo_shaped(sample_scenario())))
    try:
        scenarionet.CRACK_CLOSING_RADIUS = 0.0
        raw = ScenarioNetAdapter().load(path).map
    finally:
        scenarionet.CRACK_CLOSING_RADIUS = CRACK_CLOSING_RADIUS
    closed = ScenarioNetAdapter().load(path).map
    assert drivable_provenance(closed) == "lane_union"

    def drivable(m):
        idx = m.areas_of(MapLayer.DRIVABLE_AREA)
        return _area([(m.area_polygons[int(i)], [m.area_holes[int(j)] for j in np.flatnonzero(m.area_hole_owner == i)]) for i in idx])

    before, after = drivable(raw), drivable(closed)
    added = shapely.difference(after, before)
    pieces = [g for g in getattr(added, "geoms", [added]) if g.area > 0.01]
    assert len(pieces) >= 20  # real seams were filled ...
    assert added.area < 0.005 * before.area  # ... and they are slivers: under 0.5 % of the road
    assert shapely.difference(before, after).area < 1e-3 * before.area  # nothing drivable was lost


def _score(tmp_path: Path, scenario: dict, closing: float) -> dict:
    folder = tmp_path / f"logs_{closing}"
    folder.mkdir()
    scenario = dict(scenario, id=f"seamed_bend_{closing}")  # distinct tokens: the scorer caches per token
    (folder / "bend.pkl").write_bytes(pickle.dumps(scenario))
    run = tmp_path / f"run_{closing}"
    try:
        scenarionet.CRACK_CLOSING_RADIUS = closing
        run_stage("ingest", run, {"sources": [{"type": "scenarionet", "root": str(folder)}]}, show_progress=False)
    finally:
        scenarionet.CRACK_CLOSING_RADIUS = CRACK_CLOSING_RADIUS
    run_stage("expand", run, PLUGIN, show_progress=False)
    return run_stage("score", run, show_progress=False)["summary"]["human_dac_per_source"]


def test_human_gt_passes_dac_once_the_seams_are_closed(tmp_path):
    scenario = seamed_bend_scenario(half_width=2.0, gap=0.3)
    before = _score(tmp_path, scenario, 0.0)
    after = _score(tmp_path, scenario, CRACK_CLOSING_RADIUS)
    assert before["waymo"]["lane_union"]["scenes"] == after["waymo"]["lane_union"]["scenes"] == 12
    assert before["waymo"]["lane_union"]["human_dac"] == 0.0
    assert after["waymo"]["lane_union"]["human_dac"] == 1.0
