"""export: both exports open with datasets.load_dataset (images decoded); every SFT answer parses with the
released reward-parser rules and de-normalizes to its selected trajectory within rounding; reruns add no rows."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from export_fixtures import answer_json, cot_table, make_scene, scene_table, score_table, straight, write_upstream
from fte_pipeline.cot.prompt import SYSTEM_PROMPT, scene_user_prompt
from fte_pipeline.scene.trajectory_text import (
    TrajectoryStats,
    find_numeric_triples,
    navtrain_stats,
    rounding_tolerance,
    text_to_trajectory,
    trajectory_to_text,
)
from fte_pipeline.runner.atomic import file_sha256
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.codec import arrow_to_poses

datasets = pytest.importorskip("datasets")
PIL = pytest.importorskip("PIL.Image")

TOKENS = ["0a" * 8, "1b" * 8, "2c" * 8, "3d" * 8]
#: the hand-built scenes have no map, so they cannot be scored: the answer re-score is tested in
#: test_export_integration.py on scorable scenes
NO_RESCORE = {"rescore_metric": "none"}


def _scores(token, speed):
    human = {"token": token, "candidate_id": f"{token}:human", "kind": "human", "poses": straight(speed), "pdms": 0.9}
    cands = [
        {"token": token, "candidate_id": f"{token}:left:1:0", "kind": "inter", "intent": "left", "poses": straight(speed, 3.0, 0.2), "pdms": 0.99},
        {"token": token, "candidate_id": f"{token}:straight:1:0", "kind": "intra", "poses": straight(speed + 2.0), "pdms": 0.97},
        {"token": token, "candidate_id": f"{token}:straight:1:1", "kind": "intra", "poses": straight(speed + 2.1), "pdms": 0.96},
        {"token": token, "candidate_id": f"{token}:right:1:0", "kind": "inter", "intent": "right", "poses": straight(speed, -3.0), "pdms": 0.5},
    ]
    return [human] + cands


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """ingest (2 shards, one scene without camera) -> score -> select -> cot -> stats -> export."""
    run = tmp_path_factory.mktemp("export") / "run"
    scenes = [make_scene(TOKENS[0], 4.0), make_scene(TOKENS[1], 7.0, command=0), make_scene(TOKENS[2], 2.0, with_camera=False), make_scene(TOKENS[3], 9.0, command=2)]
    write_upstream(run, "ingest", {"scenes-00000-of-00002.parquet": scene_table(scenes[:2]), "scenes-00001-of-00002.parquet": scene_table(scenes[2:])})
    speeds = [4.0, 7.0, 2.0, 9.0]
    write_upstream(run, "score", {
        f"scores-0000{i}-of-00002.parquet": score_table(sum((_scores(t, s) for t, s in zip(TOKENS[2 * i : 2 * i + 2], speeds[2 * i : 2 * i + 2])), []))
        for i in range(2)
    })
    run_stage("select", run, show_progress=False)
    cot_files = {}
    for i in range(2):
        sel = pq.read_table(run / "select" / f"selected-0000{i}-of-00002.parquet")
        keep = [j for j, s in enumerate(sel.column("selected").to_pylist()) if s]
        sel = sel.take(keep)
        poses = arrow_to_poses(sel.column("poses"))
        rows = [
            {"token": t, "candidate_id": c, "kind": k, "poses": p, "answer": answer_json(trajectory_to_text(p, navtrain_stats()))}
            for t, c, k, p in zip(sel.column("token").to_pylist(), sel.column("candidate_id").to_pylist(), sel.column("kind").to_pylist(), poses)
        ]
        if i == 1:  # one broken answer: recorded as a failure, not exported
            rows.append(dict(rows[0], candidate_id=f"{TOKENS[2]}:broken", answer="{not json"))
        cot_files[f"cot-0000{i}-of-00002.parquet"] = cot_table(rows[::-1])
    write_upstream(run, "cot", cot_files)
    run_stage("stats", run, {"trajectories": "gt+expansions", "allow_few_points": True}, show_progress=False)
    manifest = run_stage("export", run, {**NO_RESCORE, "verl": True, "test_fraction": 0.25}, show_progress=False)
    return run, manifest


def _selected(run):
    out = {}
    for p in sorted((run / "select").glob("selected-*.parquet")):
        t = pq.read_table(p)
        for c, s, pose in zip(t.column("candidate_id").to_pylist(), t.column("selected").to_pylist(), arrow_to_poses(t.column("poses"))):
            if s:
                out[c] = pose
    return out


def test_layout_and_card(run):
    run, manifest = run
    exp = run / "export"
    assert manifest["status"] == "complete"
    assert sorted(p.name for p in exp.iterdir()) == ["README.md", "_manifest.json", "dataset_info.json", "rescore.json",
                                                     "reward.py", "rl", "sft", "stats.json", "stats_provenance.json"]
    assert all(p.suffix == ".parquet" for d in ("sft", "rl/data", "rl/verl") for p in (exp / d).iterdir())
    assert sorted(p.name for p in (exp / "sft").iterdir()) == ["train-00000-of-00002.parquet", "train-00001-of-00002.parquet"]
    assert (exp / "stats.json").read_bytes() == (run / "stats" / "stats.json").read_bytes()
    info = json.loads((exp / "dataset_info.json").read_text())
    assert info == {"fte_sft": {"file_name": "sft", "formatting": "sharegpt",
                                "columns": {"messages": "conversations", "images": "images", "system": "system"},
                                "tags": {"role_tag": "from", "content_tag": "value", "user_tag": "human", "assistant_tag": "gpt"}}}
    card = (exp / "README.md").read_text()
    assert card.startswith("---\nlicense: cc-by-nc-sa-4.0\n") and "CC BY-NC-SA 4.0" in card
    for needle in ("| navsim | 4 | CC BY-NC-SA 4.0 |", "| select | complete | 20 |", "llamafactory-cli", "rl/data@train",
                   "main_ppo", "| camera | 3 | 9 |", "| bev | 1 | 3 |", "Image policy `auto`", "| near_selected | 4 |",
                   "NAVSIM_TRAJ_PARSER_FUNC=verl.utils.reward_score.navsim.helper:parse_trajectory_string_after_tag",
                   "NAVSIM_STAT_PATH=<this folder>/stats.json", "reward.py:compute_score_easyr1",
                   "custom_reward_function.path=<this folder>/reward.py", "<this folder>/rl/verl/train-00000-of-00002.parquet",
                   f"fingerprint `{TrajectoryStats.load(exp / 'stats.json').fingerprint()}`", "num_points = 13", "**Warning**: these statistics come from only 13"):
        assert needle in card, needle
    assert manifest["num_failures"] == 1 and manifest["failures"][0]["field"] == "answer"
    for p in (exp / "sft").iterdir():
        meta = pq.read_schema(p).metadata[b"huggingface"].decode()
        assert '"List"' not in meta and '"Sequence"' not in meta


def test_sft_loads_and_answers_round_trip(run, tmp_path):
    run, _ = run
    stats = TrajectoryStats.load(run / "export" / "stats.json")
    ds = datasets.load_dataset("parquet", data_dir=str(run / "export" / "sft"), split="train", cache_dir=str(tmp_path))
    selected = _selected(run)
    assert sorted(ds["candidate_id"]) == sorted(selected)  # every selected sample exactly once
    scenes = {t: make_scene(t, s, command=c, with_camera=t != TOKENS[2]) for t, s, c in zip(TOKENS, [4.0, 7.0, 2.0, 9.0], [1, 0, 1, 2])}
    for row in ds:
        assert row["system"] == SYSTEM_PROMPT
        assert isinstance(row["images"][0], PIL.Image) and len(row["images"]) == 1
        human, gpt = row["conversations"]
        assert human["from"] == "human" and gpt["from"] == "gpt"
        assert human["value"] == scene_user_prompt(scenes[row["id"]]) and human["value"].count("<image>") == 1
        answer = json.loads(gpt["value"])
        assert list(answer) == ["critical_objects", "explanation", "meta_behaviour", "future_trajectory"]
        assert len(find_numeric_triples(gpt["value"])) == 8
        back = text_to_trajectory(gpt["value"], stats)
        assert back is not None and np.all(np.abs(back - selected[row["candidate_id"]]) <= rounding_tolerance(stats))
    bev = [r for r in ds if r["id"] == TOKENS[2]]
    assert bev and bev[0]["images"][0].format == "PNG"
    assert all(r["view"] == ("bev" if r["id"] == TOKENS[2] else "camera") for r in ds)


def test_rl_loads_one_row_per_token(run, tmp_path):
    run, _ = run
    ds = datasets.load_dataset("parquet", data_dir=str(run / "export" / "rl" / "data"), cache_dir=str(tmp_path))
    assert set(ds) == {"train", "test"} and ds["test"].num_rows == 1 and ds["train"].num_rows == 3
    assert ds["train"].column_names == ["images", "problem", "answer", "view"]
    tokens = list(ds["train"]["answer"]) + list(ds["test"]["answer"])
    assert sorted(a["token"] for a in tokens) == TOKENS
    row = ds["train"][0]
    assert isinstance(row["images"][0], PIL.Image) and row["problem"].count("<image>") == 1
    assert np.array(row["answer"]["gt"]).shape == (8, 3)
    fingerprint = TrajectoryStats.load(run / "export" / "stats.json").fingerprint()
    assert all(a["stats_fingerprint"] == fingerprint for a in tokens)
    assert sorted(list(ds["train"]["view"]) + list(ds["test"]["view"])) == ["bev", "camera", "camera", "camera"]
    verl = datasets.load_dataset("parquet", data_files=sorted(str(p) for p in (run / "export" / "rl" / "verl").glob("train-*")),
                                 split="train", cache_dir=str(tmp_path))
    assert verl.num_rows == 3 and verl[0]["prompt"][0]["role"] == "user" and isinstance(verl[0]["images"][0], PIL.Image)
    assert verl[0]["reward_model"]["ground_truth"]["token"] == verl[0]["extra_info"]["token"]
    by_card = datasets.load_dataset(str(run / "export"), "verl", cache_dir=str(tmp_path))  # the card's HF configs
    assert {k: v.num_rows for k, v in by_card.items()} == {"train": 3, "test": 1}


def test_rerun_skips_force_is_identical_and_no_duplicates(run):
    run, _ = run
    exp = run / "export"
    before = {str(p.relative_to(exp)): file_sha256(p) for p in exp.rglob("*.parquet")}
    again = run_stage("export", run, {**NO_RESCORE, "verl": True, "test_fraction": 0.25}, show_progress=False)
    assert all(s.get("skipped") for s in again["shards"].values())
    run_stage("export", run, {**NO_RESCORE, "verl": True, "test_fraction": 0.25}, force=True, show_progress=False)
    assert {str(p.relative_to(exp)): file_sha256(p) for p in exp.rglob("*.parquet")} == before
    # a new plan (verl off, one cot shard) leaves no stale shards behind
    merged = pq.read_table(sorted((run / "cot").glob("cot-*.parquet")))
    cot_backup = {p.name: p.read_bytes() for p in (run / "cot").iterdir()}
    try:
        for p in (run / "cot").glob("cot-*.parquet"):
            p.unlink()
        write_upstream(run, "cot", {"cot-00000-of-00001.parquet": merged})
        m = run_stage("export", run, {**NO_RESCORE, "test_fraction": 0.25}, show_progress=False)
        assert m["status"] == "complete"
        assert sorted(p.name for p in (exp / "sft").iterdir()) == ["train-00000-of-00001.parquet"]
        assert not list((exp / "rl" / "verl").glob("*.parquet"))
        ids = pq.read_table(exp / "sft" / "train-00000-of-00001.parquet").column("candidate_id").to_pylist()
        assert len(ids) == len(set(ids)) == len(_selected(run))
    finally:
        (run / "cot" / "cot-00000-of-00001.parquet").unlink()
        for name, data in cot_backup.items():  # the original shards and manifest
            (run / "cot" / name).write_bytes(data)


def test_empty_shards_are_not_written(tmp_path):
    """A cot shard whose samples all fail gives no SFT shard (datasets cannot read a Parquet file without rows)."""
    run = tmp_path / "run"
    scenes = [make_scene(TOKENS[0], 4.0), make_scene(TOKENS[1], 6.0)]
    write_upstream(run, "ingest", {"scenes-00000-of-00002.parquet": scene_table(scenes[:1]), "scenes-00001-of-00002.parquet": scene_table(scenes[1:])})
    good = {"token": TOKENS[0], "candidate_id": f"{TOKENS[0]}:human", "kind": "human", "poses": straight(4.0)}
    good["answer"] = answer_json(trajectory_to_text(good["poses"], navtrain_stats()))
    bad = {"token": TOKENS[1], "candidate_id": f"{TOKENS[1]}:human", "kind": "human", "poses": straight(6.0), "answer": "[]"}
    write_upstream(run, "cot", {"cot-00000-of-00002.parquet": cot_table([good]), "cot-00001-of-00002.parquet": cot_table([bad])})
    write_upstream(run, "stats", {"stats.json": navtrain_stats().to_json()}, kind="reduce")
    m = run_stage("export", run, {**NO_RESCORE, "test_fraction": 0.0}, show_progress=False)
    exp = run / "export"
    assert m["status"] == "complete" and m["num_failures"] == 1
    assert [p.name for p in (exp / "sft").iterdir()] == ["train-00000-of-00001.parquet"]
    assert sorted(p.name for p in (exp / "rl" / "data").iterdir()) == ["train-00000-of-00002.parquet", "train-00001-of-00002.parquet"]
    assert not (exp / ".staging").exists()
    ds = datasets.load_dataset("parquet", data_dir=str(exp / "sft"), split="train", cache_dir=str(tmp_path / "hf"))
    assert ds.num_rows == 1 and ds[0]["id"] == TOKENS[0]


def test_test_tokens_file_sets_the_rl_test_split(run, tmp_path):
    run, _ = run
    tokens_file = tmp_path / "test_tokens.txt"
    tokens_file.write_text(f"{TOKENS[1]}\textra column ignored\n{'f' * 16}\n")
    m = run_stage("export", run, {**NO_RESCORE, "test_tokens_file": str(tokens_file)}, show_progress=False)
    test = pq.read_table(run / "export" / "rl" / "data" / "test-00000-of-00001.parquet")
    assert m["status"] == "complete" and [a["token"] for a in test.column("answer").to_pylist()] == [TOKENS[1]]
    tokens_file.write_text(f"{TOKENS[0]}\n{TOKENS[3]}\n")  # a new list re-runs the export
    m = run_stage("export", run, {**NO_RESCORE, "test_tokens_file": str(tokens_file)}, show_progress=False)
    test = pq.read_table(run / "export" / "rl" / "data" / "test-00000-of-00001.parquet")
    assert not any(s.get("skipped") for s in m["shards"].values())
    assert [a["token"] for a in test.column("answer").to_pylist()] == [TOKENS[0], TOKENS[3]]


KILL_DURING_EXPORT = """
import os, sys
from pathlib import Path
import fte_pipeline.export.stage as export_stage
from fte_pipeline.runner.executor import run_stage

def die(card):  # every shard is written by now: SIGKILL-equivalent exit before the card
    os._exit(137)

export_stage.render_card = die
run_stage("export", Path(sys.argv[1]), {"verl": True, "test_fraction": 0.25}, force=True, show_progress=False)
"""


def _tree(folder):
    return {str(p.relative_to(folder)): file_sha256(p) for p in sorted(folder.rglob("*")) if p.is_file() and p.name not in ("_manifest.json", "_lock.json")}


def test_a_killed_export_force_leaves_the_previous_export_whole(run, monkeypatch):
    """Before: a kill during ``export --force`` left rl/ mixing old and new shards; now the export is swapped in whole."""
    import os
    import subprocess
    import sys

    from fte_pipeline.runner import atomic

    run, _ = run
    exp = run / "export"
    run_stage("export", run, {"verl": True, "test_fraction": 0.25}, force=True, show_progress=False)
    before = _tree(exp)
    proc = subprocess.run([sys.executable, "-c", KILL_DURING_EXPORT, str(run)], env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert proc.returncode == 137
    assert _tree(exp) == before  # the half-built export stayed in the staging folder
    assert (run / ".export.staging" / "sft").is_dir()
    assert (exp / "_lock.json").exists()  # the dead writer's lock, stale
    # the rerun takes over the dead writer's lock, rebuilds and swaps in one step (also without RENAME_EXCHANGE)
    monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    manifest = run_stage("export", run, {"verl": True, "test_fraction": 0.25}, force=True, show_progress=False)
    assert manifest["status"] == "complete"
    assert _tree(exp) == before and not (run / ".export.staging").exists() and not (run / ".export.old").exists()
