"""Each source's licence and terms reach the dataset card and the manifests; an unknown dataset is refused.

Before: the card declared CC BY-NC-SA 4.0 for every export, also one built only from Waymo data, and a
ScenarioNet file of an unlisted dataset got the licence "see the <dataset> dataset terms".
"""

from __future__ import annotations

import dataclasses
import pickle

import pytest

from export_fixtures import answer_json, cot_table, make_scene, scene_table, straight, write_upstream
from fte_pipeline.export.dataset_card import card_license
from fte_pipeline.scene.trajectory_text import navtrain_stats, trajectory_to_text
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.sources.base import SourceError
from fte_pipeline.sources.licenses import LICENSES, dataset_license, license_text
from fte_pipeline.sources.scenarionet import ScenarioNetAdapter
from scenarionet_fixtures import sample_scenario, truncated

TOKENS = ["d4" * 8, "e5" * 8]


def _export(tmp_path, source: str):
    run = tmp_path / source
    scenes = [dataclasses.replace(make_scene(t, 5.0), source=source, license=license_text(source)) for t in TOKENS]
    write_upstream(run, "ingest", {"scenes-00000-of-00001.parquet": scene_table(scenes)})
    text = trajectory_to_text(straight(5.0), navtrain_stats())
    rows = [{"token": t, "candidate_id": f"{t}:human", "kind": "human", "poses": straight(5.0), "answer": answer_json(text)} for t in TOKENS]
    write_upstream(run, "cot", {"cot-00000-of-00001.parquet": cot_table(rows)})
    run_stage("stats", run, {"source": "navtrain"}, show_progress=False)
    return run, run_stage("export", run, show_progress=False)


def test_a_waymo_only_export_declares_the_waymo_licence_not_cc_by_nc_sa(tmp_path):
    run, manifest = _export(tmp_path, "waymo")
    assert manifest["status"] == "complete"
    card = (run / "export" / "README.md").read_text()
    assert card.startswith("---\nlicense: other\n")
    assert "CC BY-NC-SA" not in card
    assert "Waymo Dataset License Agreement for Non-Commercial Use" in card and "https://waymo.com/open/terms/" in card
    (entry,) = manifest["shards"].values()
    assert entry["stats"]["licenses"] == {
        "waymo": {"dataset": "Waymo Open Dataset", "license": "Waymo Dataset License Agreement for Non-Commercial Use",
                  "terms": "https://waymo.com/open/terms/", "commercial": False, "scenes": 2}
    }


def test_a_nuscenes_export_keeps_cc_by_nc_sa_and_mixed_sources_are_other(tmp_path):
    run, _ = _export(tmp_path, "nuscenes")
    card = (run / "export" / "README.md").read_text()
    assert card.startswith("---\nlicense: cc-by-nc-sa-4.0\n") and "https://www.nuscenes.org/terms-of-use" in card
    mixed = {name: dataclasses.asdict(LICENSES[name]) for name in ("nuscenes", "waymo")}
    assert card_license(mixed) == "other"


def test_unknown_dataset_is_refused_at_ingest_and_at_export(tmp_path):
    scenario = truncated(sample_scenario(), 40)
    scenario["metadata"]["dataset"] = "kitti"
    path = tmp_path / "kitti.pkl"
    path.write_bytes(pickle.dumps(scenario))
    with pytest.raises(SourceError, match="no licence is known for dataset 'kitti'.*refusing to guess") as info:
        ScenarioNetAdapter().load(path)
    assert info.value.field == "metadata.dataset" and info.value.source == str(path)
    # a scene of an unregistered source (e.g. hand-made) does not get exported under a guessed licence
    run = tmp_path / "run"
    write_upstream(run, "ingest", {"scenes-00000-of-00001.parquet": scene_table([dataclasses.replace(make_scene(TOKENS[0]), source="handmade")])})
    text = trajectory_to_text(straight(5.0), navtrain_stats())
    write_upstream(run, "cot", {"cot-00000-of-00001.parquet": cot_table(
        [{"token": TOKENS[0], "candidate_id": f"{TOKENS[0]}:human", "kind": "human", "poses": straight(5.0), "answer": answer_json(text)}])})
    run_stage("stats", run, {"source": "navtrain"}, show_progress=False)
    manifest = run_stage("export", run, show_progress=False)
    (entry,) = manifest["shards"].values()
    assert manifest["status"] == "failed" and "no licence is known for dataset 'handmade'" in entry["error"]
    assert not (run / "export" / "README.md").exists()


def test_ingest_manifest_lists_each_sources_licence(tmp_path):
    folder = tmp_path / "logs"
    folder.mkdir()
    (folder / "short.pkl").write_bytes(pickle.dumps(truncated(sample_scenario(), 70)))
    manifest = run_stage("ingest", tmp_path / "run", {"sources": [{"type": "scenarionet", "root": str(folder)}]}, show_progress=False)
    assert manifest["summary"]["licenses"] == {"nuscenes": license_text("nuscenes")}
    assert dataset_license("nuscenes").terms in manifest["summary"]["licenses"]["nuscenes"]
