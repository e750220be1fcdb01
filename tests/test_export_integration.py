"""Integration: score (real) -> select -> cot (real, rules backend) -> stats -> export on hand-built scored scenes,
then the exported answers through the shipped verl / EasyR1 reward functions and the EasyR1 data paths."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import re

import numpy as np
import pyarrow.parquet as pq
import pytest

from export_fixtures import jpeg_bytes, scene_table, write_upstream
from fte_pipeline.scene.trajectory_text import TrajectoryStats, navtrain_stats, rounding_tolerance, text_to_trajectory
from fte_pipeline.rl.reward_functions import export_answers
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.codec import arrow_to_poses
from fte_pipeline.scene.datatypes import Camera
from fte_pipeline.scoring.reward import local_group_scorer, released_pdms, score_with_sdr
from score_stage_fixtures import candidates_table, road_scene

datasets = pytest.importorskip("datasets")
TOKENS = ["a1" * 8, "b2" * 8, "c3" * 8]


@pytest.fixture(scope="module")
def tail(tmp_path_factory):
    run = tmp_path_factory.mktemp("tail") / "run"
    # a registered source: the export refuses scenes whose dataset has no known licence
    scenes = [dataclasses.replace(road_scene(t, speed=s), source="nuscenes") for t, s in zip(TOKENS, (5.0, 7.0, 9.0))]
    scenes[0] = dataclasses.replace(scenes[0], camera=Camera("CAM_F0", jpeg_bytes((10, 20, 30)), 32, 24, np.eye(3), np.eye(4)),
                                    log_id="log-with-camera")  # image_policy auto: camera for that log, BEV for the other
    write_upstream(run, "ingest", {"scenes-00000-of-00002.parquet": scene_table(scenes[:2]), "scenes-00001-of-00002.parquet": scene_table(scenes[2:])})
    rows = {0: [], 1: []}
    for shard, scene in zip((0, 0, 1), scenes):
        gt = scene.ego.future_poses
        # (1.6, 0): PDMS v1.1 1.0 (comfort C on the future only) but history comfort fails: released pdms 0.83
        for k, (scale, lateral) in enumerate([(1.0, 0.2), (1.25, 0.0), (0.8, 0.1), (1.2, -0.6), (0.6, 0.0), (1.6, 0.0)]):
            poses = gt.copy()
            poses[:, 0] *= scale
            poses[:, 1] += lateral * np.linspace(0.1, 1.0, 8)
            rows[shard].append((scene.token, "straight", "intra", 1.0, k, poses))
    write_upstream(run, "expand", {f"candidates-0000{i}-of-00002.parquet": candidates_table(rows[i]) for i in (0, 1)})
    for stage, options in (("score", None), ("select", {"min_score": 0.5, "margin": 0.5}), ("cot", None),
                           ("stats", {"trajectories": "gt+expansions", "allow_few_points": True}),
                           ("export", {"test_fraction": 0.34, "verl": True})):
        manifest = run_stage(stage, run, options, show_progress=False)
        assert manifest["status"] == "complete", (stage, manifest)
    return run, {s.token: s for s in scenes}


def _selected(run):
    selected = {}
    for p in sorted((run / "select").glob("selected-*.parquet")):
        t = pq.read_table(p)
        for cid, keep, pose in zip(t.column("candidate_id").to_pylist(), t.column("selected").to_pylist(), arrow_to_poses(t.column("poses"))):
            if keep:
                selected[cid] = pose
    return selected


def _reward_module(run):
    spec = importlib.util.spec_from_file_location("exported_reward", run / "export" / "reward.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pipeline_tail_end_to_end(tail, tmp_path):
    run, _ = tail
    selected = _selected(run)
    assert len(selected) > len(TOKENS)  # some expansions survive
    stats = TrajectoryStats.load(run / "export" / "stats.json")
    rescore = json.loads((run / "export" / "rescore.json").read_text())
    dropped = {d["candidate_id"] for d in rescore["dropped"]}
    sft = datasets.load_dataset("parquet", data_dir=str(run / "export" / "sft"), split="train", cache_dir=str(tmp_path / "hf"))
    assert sorted(sft["candidate_id"]) == sorted(set(selected) - dropped)
    for row in sft:
        back = text_to_trajectory(row["conversations"][1]["value"], stats)
        assert np.all(np.abs(back - selected[row["candidate_id"]]) <= rounding_tolerance(stats))
    rl = datasets.load_dataset("parquet", data_dir=str(run / "export" / "rl" / "data"), cache_dir=str(tmp_path / "hf"))
    assert sorted(a["token"] for split in rl.values() for a in split["answer"]) == sorted(TOKENS)
    card = (run / "export" / "README.md").read_text()
    assert "| camera | 1 | " in card and "| bev | 2 | " in card


def test_rescore_keeps_only_answers_the_reward_passes(tail):
    """Selection passed every expansion at PDMS > 0.5; the export re-scores the answer text (rounded, de-normalized)
    with the released server's pdms and keeps an expansion only if > 0.95: recomputed here from the poses."""
    run, scenes = tail
    stats = TrajectoryStats.load(run / "export" / "stats.json")
    rescore = json.loads((run / "export" / "rescore.json").read_text())
    assert rescore["metric"] == "released_pdms" and rescore["min"] == 0.95
    selected = _selected(run)
    expansions = [c for c in selected if not c.endswith(":human")]
    assert rescore["checked_expansions"] == len(expansions) and rescore["checked_human"] == len(TOKENS)
    assert 0 < len(rescore["dropped"]) < len(expansions)  # the check bites on this data, and not on everything
    inputs, kinds = export_answers(run / "export")
    ids = [c for p in sorted((run / "export" / "sft").glob("*.parquet")) for c in pq.read_table(p).column("candidate_id").to_pylist()]
    for sample, cid in zip(inputs, ids):
        token = sample["ground_truth"]["token"]
        poses = text_to_trajectory(sample["response"], stats)
        score = released_pdms(score_with_sdr(scenes[token], poses[None]))[0]
        assert cid.endswith(":human") or score > 0.95, cid
    for d in rescore["dropped"]:
        assert d["score"] <= 0.95


def test_verl_and_easyr1_rewards_on_exported_answers(tail, monkeypatch):
    """The shipped reward.py: the GT answer earns what the GT trajectory earns (within 2-decimal rounding); every
    kept expansion passes; a broken answer scores 0 without raising; other statistics are refused."""
    run, scenes = tail
    monkeypatch.setenv("FTE_SCENES", str(run / "ingest"))
    module = _reward_module(run)
    inputs, kinds = export_answers(run / "export")
    easyr1 = module.compute_score_easyr1(inputs)
    # verl's NaiveRewardManager call form: keywords, plus reward-router keywords when it has a reward model
    verl = [module.compute_score(data_source="fte_navsim", solution_str=s["response"], ground_truth=s["ground_truth"],
                                 extra_info={"split": "train"}, reward_router_address=None) for s in inputs]
    assert module.REWARD_TYPE == "batch" and len(easyr1) == len(verl) == len(inputs)
    scorer = local_group_scorer(scenes)
    for sample, kind, e, v in zip(inputs, kinds, easyr1, verl):
        # the EasyR1 batch scores a token's answers in one call, verl one by one: equal up to float summation order
        assert e["overall"] == e["accuracy"] and e["format"] == v["parsed"] == 1.0
        assert v["score"] == pytest.approx(e["overall"], abs=1e-12) and v["pdms"] == pytest.approx(e["pdms"], abs=1e-12)
        if kind == "human":
            token = sample["ground_truth"]["token"]
            pdms, sdr = scorer(token, scenes[token].ego.future_poses[None])[0]
            assert abs(e["pdms"] - pdms) < 0.02 and abs(e["overall"] - sdr) < 0.02
        else:
            assert e["pdms"] > 0.95
    assert np.mean([v["score"] for v in verl]) > 0.8
    broken = {"response": '{"future_trajectory": "[PT, (+1.00, 0.00)]"}', "ground_truth": inputs[0]["ground_truth"]}
    assert module.compute_score_easyr1([broken])[0] == {"overall": 0.0, "format": 0.0, "accuracy": 0.0, "pdms": 0.0}
    assert module.compute_score("fte_navsim", "no answer at all", inputs[0]["ground_truth"])["score"] == 0.0
    unknown = dict(inputs[0]["ground_truth"], token="f" * 16)
    assert module.compute_score("fte_navsim", inputs[0]["response"], unknown)["score"] == 0.0


def test_rewards_refuse_other_stats(tail, tmp_path, monkeypatch):
    run, _ = tail
    monkeypatch.setenv("FTE_SCENES", str(run / "ingest"))
    released = tmp_path / "trajectory_stats_train.json"
    released.write_text(navtrain_stats().to_json())
    module = _reward_module(run)
    inputs, _ = export_answers(run / "export")
    monkeypatch.setenv("FTE_STATS_PATH", str(released))  # a user who keeps the released stats path
    with pytest.raises(ValueError, match="stats mismatch"):
        module.compute_score_easyr1(inputs[:1])
    with pytest.raises(ValueError, match="stats mismatch"):
        module.compute_score("fte_navsim", inputs[0]["response"], inputs[0]["ground_truth"])


def test_easyr1_data_path_loads_in_upstream_and_fork(tail, tmp_path):
    """The card's `<export>/rl/data@train`: upstream EasyR1 lists the folder and takes the first file's extension
    as the builder (`load_dataset(ext, data_dir=..., split=...)`), the Curious-VLA fork calls
    `load_dataset(path, split=...)`; both must give the same rows. The released spelling (the folder above data/)
    works in the fork only."""
    run, _ = tail
    card = (run / "export" / "README.md").read_text()
    value = re.search(r"data\.train_files=(<this folder>/\S+@\w+)", card).group(1)
    path, split = value.replace("<this folder>", str(run / "export")).split("@")
    cache = str(tmp_path / "hf")
    upstream_ext = os.path.splitext(os.listdir(path)[0])[-1][1:]
    upstream = datasets.load_dataset(upstream_ext, data_dir=path, split=split, cache_dir=cache)
    fork = datasets.load_dataset(path, split=split, cache_dir=cache)
    assert upstream_ext == "parquet" and upstream.num_rows == fork.num_rows > 0
    assert sorted(a["token"] for a in upstream["answer"]) == sorted(a["token"] for a in fork["answer"])
    released_form = str(run / "export" / "rl")
    assert datasets.load_dataset(released_form, split=split, cache_dir=cache).num_rows == fork.num_rows
    assert os.path.splitext(sorted(os.listdir(released_form))[0])[-1] == ""  # upstream would get no builder name
