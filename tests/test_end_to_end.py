"""The whole pipeline on the bundled real sample, as `make demo` runs it (small planner settings).

Checks the run's summary table, that every exported SFT sample is a selected trajectory, that a
second pass over all stages skips every shard and adds no rows, and the report's pictures.
"""

from __future__ import annotations

import json

import pyarrow.parquet as pq

from fte_pipeline.runner.report import write_report
from pipeline_fixtures import FAST, run_pipeline


def _sft_ids(run):
    ids = []
    for p in sorted((run / "export" / "sft").glob("*.parquet")):
        ids += pq.read_table(p, columns=["id"]).column("id").to_pylist()
    return ids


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
    again = run_pipeline(run)
    for name, m in again.items():
        assert m["status"] == "complete"
        assert all(e.get("skipped") for e in m["shards"].values()), name
        assert m["num_rows"] == first[name]["num_rows"], name
    after = _sft_ids(run)
    assert after == before and len(after) == len(set(after))


def test_search_sampler_on_real_scenes(demo_run):
    """The search sampler through the expand stage's code with the run's checkpoint: the scene budget holds, rounds
    and parents link up, inter-intent groups exist only for feasible intents, the in-loop scores are the score
    stage's, samples are the tracker's rollouts, deterministic."""
    import numpy as np

    from fte_pipeline.geometry.intent import agrees
    from fte_pipeline.planner.expand_stage import ExpandConfig, ExpandStage, _challenging_from_filter
    from fte_pipeline.planner.interface import DiffusionPlanner
    from fte_pipeline.runner.stage import RunContext
    from fte_pipeline.scene.codec import arrow_to_poses
    from fte_pipeline.scene.io import read_scenes
    from fte_pipeline.scoring.api import simulate_candidates
    from fte_pipeline.scoring.stage import ScoreConfig, score_scene
    from fte_pipeline.sources.intent_route import intent_routes

    run, _ = demo_run
    challenging = set()
    for p in sorted((run / "filter").glob("filter-*.parquet")):
        challenging |= _challenging_from_filter(p)
    scenes = [s for p in sorted((run / "ingest").glob("scenes-*.parquet")) for s in read_scenes(p)]
    scenes = [s for s in scenes if s.token in challenging][:3] + [s for s in scenes if s.token not in challenging][:2]
    planner = DiffusionPlanner.load(str(run / "train-planner" / "planner.pt"))
    # a scene budget of 12: a lone group gets all 4 + 2 + 2 rounds, 2 groups 6 each (4 + 2), 3 or 4 groups 4 or 3 (round 0 only)
    config = ExpandConfig(sampler="search", search_round_sizes=[4, 2, 2], search_noise_scales=[1.2, 1.0, 1.0],
                          search_start_steps=[4, 4, 4], search_scene_budget=12)
    ctx = RunContext(run_dir=run, stage="expand", show_progress=False)
    table, failures, stats = ExpandStage().expand(planner, scenes, challenging, config, ctx, source="test")
    again, _, _ = ExpandStage().expand(planner, scenes, challenging, config, ctx, source="test")
    assert table.equals(again) and not failures
    frame = table.to_pandas()
    groups = frame.groupby("token").intent.nunique()
    assert (frame.groupby("token").size() <= 12).all() and (groups > 1).any() and (groups == 1).any()
    # a group runs its planned rounds, or stops at round 2 when nothing passed after the widening round 1
    rounds = frame.groupby(["token", "intent"])["round"].apply(lambda r: sorted(r.value_counts().to_dict().items()))
    plan = {1: [(0, 4), (1, 2), (2, 2)], 2: [(0, 4), (1, 2)], 3: [(0, 4)], 4: [(0, 3)]}
    for (token, _), got in rounds.items():
        full = plan[int(groups[token])]
        assert got == full or (got == full[:2] and len(full) == 3), (token, got)
    stopped = int(sum(len(got) == 2 and int(groups[t]) == 1 for (t, _), got in rounds.items()))
    assert frame.candidate_id.is_unique and stats["scorer_calls"] == len(frame)
    assert stats["stopped_groups"] == ({"round2": stopped} if stopped else {})
    ids = set(frame.candidate_id)
    later = frame[frame["round"] > 0]
    widened = later[later.parent.str.startswith("anchor:")]
    assert (widened["round"] == 1).all() and widened.groupby(["token", "intent"]).ngroups == stats["widened_groups"]
    later = later[~later.parent.str.startswith("anchor:")]
    assert later.parent.isin(ids).all() and frame[frame["round"] == 0].parent.str.startswith("anchor:").all()
    assert frame[frame["round"] == 0].parent.str.startswith("anchor:pdm").any()  # PDM-Closed's proposals are anchors
    parent_round = later.parent.map(dict(zip(frame.candidate_id, frame["round"])))
    assert (parent_round < later["round"]).all()
    all_poses = arrow_to_poses(table.column("poses"))
    # every sample is the scorer's tracker rollout of the denoised one (round 0 starts from anchors either way)
    raw, _, _ = ExpandStage().expand(planner, scenes[-1:], set(), ExpandConfig(**{**config.__dict__, "search_project": False}), ctx, "test")
    raw_frame = raw.to_pandas()
    first = raw_frame.index[raw_frame["round"] == 0].to_numpy()
    rows = frame.index[(frame.token == scenes[-1].token) & (frame["round"] == 0)].to_numpy()
    assert frame.candidate_id[rows].tolist() == raw_frame.candidate_id[first].tolist()
    tracked = simulate_candidates(scenes[-1], arrow_to_poses(raw.column("poses"))[first])[:, 5::5, :3]
    np.testing.assert_allclose(all_poses[rows], tracked, atol=1e-4)
    assert np.abs(all_poses[rows] - arrow_to_poses(raw.column("poses"))[first]).max() > 0.05  # the projection moved them
    # parents pass the select bar under the score stage's own scores and show their group's intent
    scores = {}
    for scene in scenes:
        rows = frame[frame.token == scene.token]
        scored = score_scene(scene, table.take(rows.index.to_numpy()), all_poses[rows.index.to_numpy()], ScoreConfig(),
                             ScoreConfig().scorer_config()).to_pandas()
        human = float(scored.pdms.iloc[0])
        scores |= {c: (p, human) for c, p in zip(scored.candidate_id.iloc[1:], scored.pdms.iloc[1:])}
    assert all(scores[p][0] > 0.95 and scores[p][0] >= scores[p][1] for p in later.parent)
    end = dict(zip(frame.candidate_id, all_poses[:, -1]))
    assert agrees(later.intent.to_numpy(object), np.stack([end[p] for p in later.parent])).all() if len(later) else True
    for scene in scenes:
        routes = intent_routes(scene)
        inter = set(frame[(frame.token == scene.token) & (frame.kind == "inter")].intent)
        if scene.token in challenging:
            feasible = {i for i in ("left", "straight", "right") if routes[i].route is not None} - {scene.ego.command_name}
            assert inter - {"unknown"} <= feasible and "unknown" in inter
            recorded = {tuple(x) for x in stats["infeasible"] if x[0] == scene.token}
            no_route = {(scene.token, i, routes[i].reason) for i in ("left", "straight", "right")
                        if routes[i].route is None and i != scene.ego.command_name}
            assert no_route <= recorded and all("geometry at 4 s" in r for _, _, r in recorded - no_route)
            assert {i for _, i, _ in recorded}.isdisjoint(inter)
        else:
            assert not inter
    scene = scenes[0]
    rows = frame[frame.token == scene.token]
    poses = arrow_to_poses(table.column("poses"))[rows.index.to_numpy()]
    scored = score_scene(scene, table.take(rows.index.to_numpy()), poses, ScoreConfig(),
                         ScoreConfig().scorer_config()).to_pandas()
    assert np.isfinite(scored.pdms).all() and (scored["route"].iloc[1:][rows.kind.to_numpy() == "intra"] == "scene").all()
