"""Output files follow the umask; a lane side the source bounds by a road edge is a ROAD_EDGE.

Before: every atomically written file was owner-only (0600, ``mkstemp``'s mode), and a Waymo lane boundary
of type TYPE_UNKNOWN that names a curb (a ``ROAD_EDGE_*`` feature) gave the lane side the mark UNKNOWN.
"""

from __future__ import annotations

import os
import pickle
import stat

import numpy as np
import pytest

from fte_pipeline.runner.atomic import atomic_write_text
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.sources.scenarionet import ScenarioNetAdapter
from scenarionet_fixtures import seamed_bend_scenario


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o027, 0o640), (0o077, 0o600)])
def test_outputs_follow_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        path = atomic_write_text(tmp_path / "a.json", "{}")
        manifest = run_stage("runner_toy_stage:ToyStage", tmp_path / "run", {"num_shards": 1}, show_progress=False)
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == mode
    for name in [*manifest["shards"], "_manifest.json"]:
        assert stat.S_IMODE((tmp_path / "run" / "toy" / name).stat().st_mode) == mode


def test_unknown_typed_boundary_naming_a_road_edge_is_a_road_edge(tmp_path):
    scenario = seamed_bend_scenario(half_width=1.8)
    features = scenario["map_features"]
    approach = features["100"]
    edge = np.asarray(approach["polyline"], dtype=np.float64).copy()
    edge[:, 1] -= 1.8  # the curb along the approach lane's right side (the lane heads +x)
    features["900"] = {"type": "ROAD_EDGE_BOUNDARY", "polyline": edge}
    unknown = {"lane_start_index": "0", "lane_end_index": "1", "boundary_type": "UNKNOWN_LINE"}
    approach["right_boundaries"] = [dict(unknown, boundary_feature_id="900")]
    approach["left_boundaries"] = [dict(unknown, boundary_feature_id="12345")]  # names nothing: stays unknown
    path = tmp_path / "curb.pkl"
    path.write_bytes(pickle.dumps(scenario))
    m = ScenarioNetAdapter().load(path).map
    lane = list(m.lane_ids).index("100")
    assert m.lane_right_marks[lane] == "ROAD_EDGE"
    assert m.lane_left_marks[lane] == "UNKNOWN"
