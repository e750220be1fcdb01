"""Expansion benchmark: the paper's DDIM sampler against the search sampler, side by side, on held-out scenes.

Uses a run that went through ``ingest``, ``filter`` and ``train-planner`` (default ``runs/demo``) for the
planner checkpoint. The held-out scenes (``--heldout``): ``auto`` (default) ingests and filters the full real
logs of ``../shared/data`` (Argoverse 2 sensor + motion forecasting, nuScenes ScenarioNet) once into
``<runs-root>/heldout`` with the stages' own defaults and takes every scene whose log is not among the
checkpoint's ``train_logs`` (log split: the planner never saw them); without ``../shared`` it falls back to
the planner run's own validation logs (``val_logs``), as does ``--heldout val``; ``--heldout RUN`` takes
another run under ``--runs-root`` with ``ingest`` and ``filter`` done. Challenging flags come from that run's
``filter`` shards. Both samplers run through the
expand stage's own code (``ExpandStage.expand``) with the same checkpoint (ddim: k = 32 x noise scales 1.0,
1.5 per (scene, intent) group, so up to 256 scorer calls in a challenging scene; search: the stage defaults,
at most 256 scorer calls per scene split over its groups), then the score stage's ``score_scene`` and the
select stage's ``select_rows`` with their defaults. ``--set FIELD=JSON`` changes search options (``--select FIELD=JSON`` select options, both samplers) for a
comparison, ``--reselect VARIANT ...`` also re-selects the same scored samples with each variant of the select
options (printing its figures; no extra expansion), ``--every N`` takes every N-th held-out scene, ``--samplers``
runs one of the two.

One line per sampler (``sampler=ddim ...``), the search sampler's last and without the prefix:
``pass95=<share of scored samples with PDMS > 0.95 and >= human> kept_per_scene=<non-GT kept>
pfde_kept=<mean pairwise FDE of each scene's kept set incl. the human, m, over scenes with a kept expansion>
inter_scenes=<share of challenging scenes with a kept sample of a non-GT intent> calls_per_scene=<scorer calls>
s_per_scene=<expand + score wall seconds>``. Before them: the per-intent table (groups, samples, kept), the
intent-geometry confusion table of the kept samples and their jerk / lateral acceleration against the human's.
The search sampler also prints its widened / stopped groups and the pass share by round.
``--pictures DIR`` also draws anchors, rounds and kept samples of three scenes (BEV PNGs).

    .venv/bin/python benchmarks/bench_expansion.py [--run demo] [--runs-root runs] [--heldout auto|val|RUN] [--threads 1]
        [--pictures docs/images]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fte_pipeline.geometry.intent import geometric_intent  # noqa: E402
from fte_pipeline.geometry.kinematics import lateral_acceleration, longitudinal_jerk  # noqa: E402
from fte_pipeline.planner.expand_stage import ExpandConfig, ExpandStage, _challenging_from_filter  # noqa: E402
from fte_pipeline.planner.interface import DiffusionPlanner  # noqa: E402
from fte_pipeline.runner.stage import RunContext  # noqa: E402
from fte_pipeline.scene.codec import arrow_to_poses  # noqa: E402
from fte_pipeline.scene.datatypes import Scene  # noqa: E402
from fte_pipeline.scene.io import read_scenes  # noqa: E402
from fte_pipeline.scoring.stage import ScoreConfig, _to_table, score_scene  # noqa: E402
from fte_pipeline.selection.stage import SelectConfig, select_rows  # noqa: E402

SAMPLERS = {
    "ddim": {"sampler": "ddim", "k": 32, "k_inter": 32, "noise_scales": [1.0, 1.5]},
    "search": {"sampler": "search"},  # the stage defaults (stages/expand.yaml)
}


SHARED_SOURCES = ("av2:av2/sensor", "av2_motion:av2/motion_forecasting", "scenarionet:nuscenes_mini_scenarionet")


def _ingest_shared(runs_root: Path, name: str, shared: Path) -> None:
    """``fte ingest`` (the shared data's sources) and ``fte filter`` into ``runs_root/name``, with the stage defaults."""
    import subprocess

    sources = [f"{s.split(':')[0]}:{shared / s.split(':')[1]}" for s in SHARED_SOURCES]
    for argv in (["ingest", "--sources", *sources], ["filter"]):
        subprocess.run([sys.executable, "-m", "fte_pipeline.cli", argv[0], "--run", name, "--runs-root", str(runs_root),
                        "--no-progress", *argv[1:]], check=True, cwd=REPO)


def held_out(planner_run: Path, runs_root: Path, heldout: str) -> tuple[list[Scene], set[str], list[str]]:
    """The held-out scenes (see the module docstring), the challenging tokens among them, their log ids."""
    training = json.loads((planner_run / "train-planner" / "training.json").read_text())
    shared = REPO.parent / "shared" / "data"
    if heldout == "auto":
        heldout = "heldout" if shared.is_dir() else "val"
    if heldout == "val":
        run, keep = planner_run, set(training["val_logs"])
        if not keep:
            raise SystemExit(f"{planner_run}/train-planner/training.json has no val_logs: train with a validation split")
    else:
        run, keep = runs_root / heldout, None
        if not (run / "filter" / "_manifest.json").is_file():
            if heldout != "heldout" or not shared.is_dir():
                raise SystemExit(f"{run} has no ingest + filter output (run `fte ingest` and `fte filter` on it first)")
            _ingest_shared(runs_root, heldout, shared)
    trained = set(training["train_logs"])
    scenes = [s for p in sorted((run / "ingest").glob("scenes-*.parquet")) for s in read_scenes(p)
              if s.log_id not in trained and (keep is None or s.log_id in keep)]
    challenging: set[str] = set()
    for p in sorted((run / "filter").glob("filter-*.parquet")):
        challenging |= _challenging_from_filter(p)
    return scenes, challenging & {s.token for s in scenes}, sorted({s.log_id for s in scenes})


def run_sampler(name: str, planner: DiffusionPlanner, scenes: list[Scene], challenging: set[str], run: Path, seed: int,
                overrides: dict | None = None, select: dict | None = None):
    """Expand + score + select of one sampler (``overrides``: ExpandConfig fields of the search sampler;
    ``select``: SelectConfig fields, both samplers): (selected frame, expand stats, wall seconds, score table)."""
    config = ExpandConfig(**{**SAMPLERS[name], **((overrides or {}) if name == "search" else {})})
    ctx = RunContext(run_dir=run, stage="expand", seed=seed, show_progress=False)
    start = time.perf_counter()
    table, failures, stats = ExpandStage().expand(planner, scenes, challenging, config, ctx, source=str(run / "ingest"))
    poses = arrow_to_poses(table.column("poses"))
    by_token: dict[str, list[int]] = {}
    for i, token in enumerate(table.column("token").to_pylist()):
        by_token.setdefault(token, []).append(i)
    rows = {s.token: np.asarray(by_token.get(s.token, []), dtype=np.int64) for s in scenes}
    tables = [score_scene(s, table.take(rows[s.token]), poses[rows[s.token]], ScoreConfig(), ScoreConfig().scorer_config())
              for s in scenes]
    seconds = time.perf_counter() - start
    scored = _to_table(tables)
    selected, _ = select_rows(scored, SelectConfig(**(select or {})))
    if failures:
        print(f"# {name}: {len(failures)} failures, e.g. {failures[0].error}")
    return selected.to_pandas(), stats, seconds, scored


def _kinematics(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|longitudinal jerk| (m/s^3) and |lateral acceleration| (m/s^2) of (K, 8, 3) trajectories from t0 (2 Hz)."""
    return longitudinal_jerk(poses).ravel(), lateral_acceleration(poses).ravel()  # per step |v x yaw rate| from the poses' heading


def figures(name: str, frame: pd.DataFrame, scenes: list[Scene], challenging: set[str], stats: dict) -> str:
    cand = frame[frame.kind != "human"]
    human = frame[frame.kind == "human"].set_index("token")
    human_pdms = cand.token.map(human.pdms)
    pass95 = float(((cand.pdms > 0.95) & (cand.pdms >= human_pdms)).mean())
    kept = cand[cand.selected]
    all_poses = np.stack(frame.poses.to_numpy()).reshape(-1, 8, 3)
    pfde = []
    for token, rows in frame[frame.selected].groupby("token"):
        if len(rows) < 2:
            continue
        end = all_poses[rows.index.to_numpy(), -1, :2]
        d = np.linalg.norm(end[:, None] - end[None], axis=-1)
        pfde.append(d[np.triu_indices(len(end), 1)].mean())
    own = {s.token: s.ego.command_name for s in scenes}
    inter_kept = {t for t, i, k in zip(kept.token, kept.intent, kept.kind) if k == "inter" and i != own[t]}
    inter = len(inter_kept & challenging) / max(len(challenging), 1)
    calls = len(cand) / len(scenes)
    return (f"pass95={pass95:.3f} kept_per_scene={len(kept) / len(scenes):.2f} pfde_kept={np.mean(pfde) if pfde else 0.0:.2f} "
            f"inter_scenes={inter:.2f} calls_per_scene={calls:.1f}")


def tables(name: str, frame: pd.DataFrame) -> None:
    cand = frame[frame.kind != "human"].copy()
    print(f"# {name}: per (kind, intent): groups (scenes), samples, kept")
    per = cand.groupby(["kind", "intent"]).agg(scenes=("token", "nunique"), samples=("token", "size"), kept=("selected", "sum"))
    print(per.to_string())
    kept = cand[cand.selected]
    if len(kept):
        geo = geometric_intent(np.stack(kept.poses.to_numpy()).reshape(-1, 8, 3)[:, -1])
        print(f"# {name}: intent-geometry confusion of the kept samples (rows: label, columns: 4 s geometry)")
        print(pd.crosstab([kept.kind.to_numpy(), kept.intent.to_numpy()], geo, rownames=["kind", "intent"], colnames=["geometry"]).to_string())
        human = np.stack(frame[frame.kind == "human"].poses.to_numpy()).reshape(-1, 8, 3)
        kj, kl = _kinematics(np.stack(kept.poses.to_numpy()).reshape(-1, 8, 3))
        hj, hl = _kinematics(human)
        q = [50, 90, 99]
        print(f"# {name}: |jerk| m/s^3 p50/p90/p99 kept {np.percentile(kj, q).round(2).tolist()} human {np.percentile(hj, q).round(2).tolist()}; "
              f"|lat acc| m/s^2 kept {np.percentile(kl, q).round(2).tolist()} human {np.percentile(hl, q).round(2).tolist()}")
        like_with_like(name, frame)


#: A scene's human "turns" where its peak |lateral acceleration| over the 8 steps reaches this, m/s^2.
TURNING_HUMAN = 0.5


def like_with_like(name: str, frame: pd.DataFrame) -> None:
    """Kept samples' |lateral acceleration| p50 / p90 / p99 (m/s^2) beside the humans of the same scenes, split by
    whether the scene's human drives straight or turns (peak < / >= TURNING_HUMAN), and per (kind, intent)."""
    q = [50, 90, 99]
    poses = np.stack(frame.poses.to_numpy()).reshape(-1, 8, 3)
    lat = lateral_acceleration(poses)
    is_human = (frame.kind == "human").to_numpy()
    human_of = dict(zip(frame.token[is_human], np.flatnonzero(is_human)))
    kept = np.flatnonzero(frame.selected.to_numpy() & ~is_human)
    turns = {t: lat[i].max() >= TURNING_HUMAN for t, i in human_of.items()}
    for label, want in (("human drives straight", False), ("human turns", True)):
        rows = kept[[turns[t] == want for t in frame.token.to_numpy()[kept]]]
        if not len(rows):
            continue
        humans = [human_of[t] for t in sorted(set(frame.token.to_numpy()[rows]))]
        print(f"# {name}: like with like, scenes where the {label}: {len(rows)} kept |lat acc| "
              f"{np.percentile(lat[rows], q).round(2).tolist()}, their {len(humans)} humans {np.percentile(lat[humans], q).round(2).tolist()}")
    sub = frame.iloc[kept]
    for (kind, intent), rows in sub.groupby(["kind", "intent"]).indices.items():
        print(f"# {name}: kept {kind} {intent}: {len(rows)} samples, |lat acc| {np.percentile(lat[kept[rows]], q).round(2).tolist()}")


def pictures(out: Path, frame: pd.DataFrame, scenes: list[Scene], planner_run: Path) -> None:
    """Anchors, rounds and kept samples of three scenes with kept inter-intent or many kept samples."""
    from fte_pipeline.planner.anchors import build_anchors, pdm_closed_anchors
    from fte_pipeline.scoring.config import ScorerConfig
    from fte_pipeline.visualization.bev import plot_scene
    import matplotlib.pyplot as plt

    by_token = {s.token: s for s in scenes}
    kept = frame[frame.selected & (frame.kind != "human")]
    order = kept.groupby("token").agg(n=("token", "size"), inter=("kind", lambda k: (k == "inter").sum())).sort_values(["inter", "n"], ascending=False)
    out.mkdir(parents=True, exist_ok=True)
    for j, token in enumerate(order.index[:3]):
        scene = by_token[token]
        rows = frame[frame.token == token]
        poses = np.stack(rows.poses.to_numpy()).reshape(-1, 8, 3)
        defaults = ExpandConfig()
        pdm, limit = pdm_closed_anchors(scene, ScorerConfig())
        own = build_anchors(scene, scene.route, defaults.anchor_offsets, defaults.anchor_speed_fractions, defaults.anchor_human_scales, limit,
                            defaults.anchor_human_path)
        anchors = np.concatenate([pdm.poses, own.poses])
        fig, axes = plt.subplots(1, 3, figsize=(13, 4.6))
        plot_scene(scene, anchors, ax=axes[0], colors="#7f7f7f", title="anchors (own intent, PDM-Closed + map)")
        colours = np.array(["#1f77b4", "#ff7f0e", "#2ca02c"])[np.clip(rows["round"].to_numpy(), 0, 2)]
        plot_scene(scene, poses, ax=axes[1], colors=list(colours), title="round 0 / 1 / 2+ (blue / orange / green)")
        sel = rows.selected.to_numpy() & (rows.kind.to_numpy() != "human")
        intent_colour = {"left": "#1f77b4", "straight": "#2ca02c", "right": "#9467bd", "unknown": "#7f7f7f"}
        plot_scene(scene, poses[sel], ax=axes[2], colors=[intent_colour[i] for i in rows.intent[sel]],
                   title=f"kept: {sel.sum()} (left blue, straight green, right purple)")
        fig.tight_layout()
        fig.savefig(out / f"search_bev_{j}.png", dpi=60)
        plt.close(fig)


def reselect(name: str, scored, select: dict, variants: list[str], scenes: list[Scene], challenging: set[str]) -> None:
    """The figures and kept / human |lateral acceleration| of the same scored samples re-selected with each
    variant (comma-separated FIELD=JSON SelectConfig fields over ``select``)."""
    q = [50, 90, 99]
    for variant in variants:
        fields = {k: json.loads(v) for k, v in (item.split("=", 1) for item in variant.split(","))}
        frame = select_rows(scored, SelectConfig(**{**select, **fields}))[0].to_pandas()
        kept = np.stack(frame.poses[frame.selected & (frame.kind != "human")].to_numpy()).reshape(-1, 8, 3)
        human = np.stack(frame.poses[frame.kind == "human"].to_numpy()).reshape(-1, 8, 3)
        print(f"# {name} re-selected with {variant}: {figures(name, frame, scenes, challenging, {})} |lat acc| kept "
              f"{np.percentile(lateral_acceleration(kept), q).round(2).tolist()} human {np.percentile(lateral_acceleration(human), q).round(2).tolist()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", default="demo", help="run under --runs-root with train-planner done (its checkpoint is benchmarked)")
    parser.add_argument("--runs-root", default=str(REPO / "runs"), help="folder of the runs")
    parser.add_argument("--heldout", default="auto", help="auto (../shared's logs, else val), val (the planner run's val_logs) "
                        "or a run under --runs-root with ingest + filter done; training logs are always left out")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--every", type=int, default=1, help="take every n-th held-out scene (1: all; a quicker look while tuning)")
    parser.add_argument("--samplers", nargs="+", default=list(SAMPLERS), choices=list(SAMPLERS), help="samplers to run (default both)")
    parser.add_argument("--select", nargs="*", default=[], metavar="FIELD=JSON",
                        help="select options other than the stage defaults (both samplers), e.g. tie_break='\"lateral_acc\"' (JSON)")
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=JSON",
                        help="search sampler options other than the stage defaults, e.g. search_perturb_lateral=1.0 search_keep_speed=false")
    parser.add_argument("--reselect", nargs="*", default=[], metavar="FIELD=JSON[,FIELD=JSON]",
                        help="also re-select each sampler's scored samples with these select options (one variant per argument)")
    parser.add_argument("--pictures", default="", help="folder for the BEV pictures of the search sampler (empty: none)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    run = Path(args.runs_root) / args.run
    scenes, challenging, logs = held_out(run, Path(args.runs_root), args.heldout)
    scenes = scenes[:: max(args.every, 1)]
    challenging &= {s.token for s in scenes}
    planner = DiffusionPlanner.load(str(run / "train-planner" / "planner.pt"))
    print(f"# {len(scenes)} held-out scenes from {len(logs)} logs never trained on {logs}, {len(challenging)} challenging")
    lines = {}
    for name in args.samplers:
        overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
        frame, stats, seconds, scored = run_sampler(name, planner, scenes, challenging, run, args.seed, overrides,
                                            {k: json.loads(v) for k, v in (item.split('=', 1) for item in args.select)})
        tables(name, frame)
        reselect(name, scored, {k: json.loads(v) for k, v in (item.split('=', 1) for item in args.select)}, args.reselect, scenes, challenging)
        if name == "search":
            print(f"# search: infeasible intents: {len(stats.get('infeasible', []))}; groups per intent: {stats.get('intents')}")
            cand = frame[frame.kind != "human"]
            ok = (cand.pdms > 0.95) & (cand.pdms >= cand.token.map(frame[frame.kind == "human"].set_index("token").pdms))
            print(f"# search: {stats.get('groups')} groups, widened {stats.get('widened_groups')}, stopped {stats.get('stopped_groups')}; "
                  f"samples / pass share by round: {cand['round'].value_counts().sort_index().to_dict()} / "
                  f"{ok.groupby(cand['round']).mean().round(2).to_dict()}")
            if args.pictures:
                pictures(Path(args.pictures), frame, scenes, run)
        lines[name] = f"sampler={name} " + figures(name, frame, scenes, challenging, stats) + f" s_per_scene={seconds / len(scenes):.2f}"
    for name in args.samplers:
        print(lines[name].removeprefix("sampler=search ") if name == "search" else lines[name])


if __name__ == "__main__":
    main()
