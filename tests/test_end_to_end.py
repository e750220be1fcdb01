"""The whole pipeline on the bundled real sample, as `make demo` runs it (small planner settings).

Checks the run's summary table, that every exported SFT sample is a selected trajectory, that a
second pass over all stages skips every shard and adds no rows, and the report's pictures.
"""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest

from fte_pipeline.runner.executor import run_stage
from fte_pipeline.runner.registry import STAGES
from fte_pipeline.runner.report import write_report

FAST = {
    "train-planner": {"epochs": 3, "train_stride_s": 0.5, "d_model": 64, "num_layers": 2},
    "expand": {"k": 8, "k_inter": 4, "noise_scales": [1.0]},
    "stats": {"source": "navtrain"},  # as `make demo`: the sample's 91 GT futures are below min_points
}


def _run_all(run, **kwargs):
    return {name: run_stage(name, run, FAST.get(name), show_progress=False, **kwargs) for name in STAGES}


def _sft_ids(run):
    ids = []
    for p in sorted((run / "export" / "sft").glob("*.parquet")):
        ids += pq.read_table(p, columns=["id"]).column("id").to_pylist()
    return ids


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("e2e") / "demo"
    manifests = _run_all(run)
    return run, manifests


def test_every_stage_completes_on_the_real_sample(demo_run):
    run, manifests = demo_run
    for name, m in manifests.items():
        assert m["status"] == "complete", (name, m.get("shards"))
    summary = write_report(run)
    table = summary["table"]
    assert table["scenes"] == manifests["ingest"]["num_rows"] > 80
    assert set(summary["scenes_per_source"]) == {"av2", "nuscenes"}
    assert 0 < table["challenging scenes"] < table["scenes"]
    k = FAST["expand"]["k"]
    expected = k * table["scenes"] + 3 * FAST["expand"]["k_inter"] * table["challenging scenes"]
    assert table["candidates"] == expected
    assert table["after diversity"] <= table["passing safety"] <= table["candidates"]
    # one RL row per scene the image policy keeps; one SFT row per kept scene's GT and re-score-passing expansion
    skipped = {f["scene"] for f in manifests["export"]["failures"] if f["field"] == "camera"}
    assert table["RL rows"] == table["scenes"] - len(skipped)
    assert table["SFT rows"] == len(_sft_ids(run)) >= table["RL rows"]
    report = (run / "report" / "report.md").read_text()
    assert "| scenes |" in report and "pdms_hist.png" in report
    assert (run / "report" / "pdms_hist.png").stat().st_size > 5_000


def test_exported_samples_are_selected_rows(demo_run):
    run, _ = demo_run
    selected = set()
    for p in sorted((run / "select").glob("selected-*.parquet")):
        t = pq.read_table(p, columns=["candidate_id", "selected"]).to_pandas()
        selected |= set(t.loc[t["selected"], "candidate_id"])
    sft = []
    for p in sorted((run / "export" / "sft").glob("*.parquet")):
        sft += pq.read_table(p, columns=["candidate_id"]).column("candidate_id").to_pylist()
    # every exported sample is selected; a selected one is missing only if the image policy skipped its scene or
    # its answer failed the re-score (listed in rescore.json)
    manifest = json.loads((run / "export" / "_manifest.json").read_text())
    skipped = {f["scene"] for f in manifest["failures"] if f["field"] == "camera"}
    dropped = {d["candidate_id"] for d in json.loads((run / "export" / "rescore.json").read_text())["dropped"]}
    assert sft and set(sft) == {c for c in selected if c.split(":")[0] not in skipped} - dropped
    assert len(sft) == len(set(sft))
    stats = json.loads((run / "export" / "stats.json").read_text())
    assert set(stats) >= {"mean", "std", "num_points"}


def test_resumed_pipeline_skips_everything_and_adds_no_rows(demo_run):
    run, first = demo_run
    before = _sft_ids(run)
    again = _run_all(run)
    for name, m in again.items():
        assert m["status"] == "complete"
        assert all(e.get("skipped") for e in m["shards"].values()), name
        assert m["num_rows"] == first[name]["num_rows"], name
    after = _sft_ids(run)
    assert after == before and len(after) == len(set(after))
