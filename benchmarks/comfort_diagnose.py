"""Where the search sampler's kept samples' lateral acceleration comes from (issue 10, comfort diagnosis).

Runs the search sampler as ``bench_expansion.py`` does (same held-out scenes, checkpoint, options), recording
every planner call's input (anchors / perturbed parents) and the samples before and after the kinematic
projection, then prints |lateral acceleration| p50 / p90 / p99 (``bench_expansion._kinematics``: per
waypoint |v x yaw rate| from the poses' heading, 2 Hz, from t0), m/s^2, split by stage, kind, intent, round,
parent (PDM-Closed anchor, map anchor, perturbed child), speed, waypoint, and kept against the human of the
same scene (scenes whose human drives straight / turns); the kept set's composition by root anchor path kind
(path-kept or not, ``search_along_path``) and by geometry (on the human's own line within
:data:`LATERAL_SAME_M`, or laterally distinct), and why candidates of each root kind were not kept. Whether lateral shifts matter is tested by
re-running with ``--set search_perturb_lateral=0`` (the shift is not recorded per sample).

    PYTHONPATH=$PWD .venv/bin/python benchmarks/comfort_diagnose.py --every 4 [--set FIELD=JSON ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import fte_pipeline.planner.search as search_mod  # noqa: E402
from bench_expansion import _kinematics, figures, held_out, run_sampler  # noqa: E402
from fte_pipeline.planner.anchors import human_path  # noqa: E402
from fte_pipeline.planner.expand_stage import ExpandConfig  # noqa: E402
from fte_pipeline.planner.interface import DiffusionPlanner  # noqa: E402
from fte_pipeline.planner.search import anchor_path_kind  # noqa: E402

Q = [50, 90, 99]
#: a kept sample whose every waypoint lies within this of the human's own path is a speed variant of it, m.
LATERAL_SAME_M = 0.5


def _off_human_path(scene, poses: np.ndarray) -> float:
    """Largest distance of (8, 3) ``poses``' xy from the human's own path (anchors.human_path; the logged
    poses where the human stands), m."""
    line = human_path(scene)
    if len(line) < 2:
        line = np.concatenate([np.zeros((1, 3)), np.asarray(scene.ego.future_poses)])
    a, b = line[:-1, :2], line[1:, :2]
    ab = b - a
    q = poses[:, None, :2]
    u = np.clip(np.einsum("ksc,sc->ks", q - a, ab) / np.maximum(np.einsum("sc,sc->s", ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(q - (a + u[..., None] * ab), axis=-1).min(axis=1).max())


def lat(poses: np.ndarray) -> np.ndarray:
    """(N, 8) |lateral acceleration| per waypoint, m/s^2 (the benchmark's measure)."""
    return _kinematics(np.asarray(poses, dtype=np.float64).reshape(-1, 8, 3))[1].reshape(-1, 8)


def path_lat(poses: np.ndarray) -> np.ndarray:
    """(N, 8) the same measure with the heading taken from the xy path (direction of travel) instead of the poses."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 8, 3)
    xy = np.concatenate([np.zeros((len(p), 1, 2)), p[:, :, :2]], axis=1)
    d = np.diff(xy, axis=1)
    h = np.unwrap(np.concatenate([np.zeros((len(p), 1)), np.arctan2(d[..., 1], d[..., 0])], axis=1), axis=1)
    moving = np.linalg.norm(d, axis=2) > 0.1
    h[:, 1:] = np.where(moving, h[:, 1:], np.concatenate([np.zeros((len(p), 1)), p[:, :, 2]], axis=1)[:, 1:])
    q = p.copy()
    q[:, :, 2] = h[:, 1:]
    return lat(q)


def row(label: str, values: np.ndarray, n: int | None = None) -> None:
    values = np.asarray(values).ravel()
    if len(values) == 0:
        print(f"{label:<44} (none)")
        return
    print(f"{label:<44} n={n if n is not None else len(values):>7} " + " ".join(f"{x:5.2f}" for x in np.percentile(values, Q)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", default="demo")
    parser.add_argument("--runs-root", default=str(REPO / "runs"))
    parser.add_argument("--every", type=int, default=4)
    parser.add_argument("--select", nargs="*", default=[], metavar="FIELD=JSON",
                        help="select options other than the stage defaults (both samplers), e.g. tie_break='\"lateral_acc\"' (JSON)")
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=JSON")
    args = parser.parse_args()
    torch.set_num_threads(1)
    run = Path(args.runs_root) / args.run
    scenes, challenging, _ = held_out(run, Path(args.runs_root), "auto")
    scenes = scenes[:: args.every]
    by_scene = {s.token: s for s in scenes}
    challenging &= {s.token for s in scenes}
    planner = DiffusionPlanner.load(str(run / "train-planner" / "planner.pt"))

    calls = {"refine_in": [], "refine_out": [], "proj_in": [], "proj_out": [], "proj_token": []}
    refine, simulate = planner.refine_features, search_mod.simulate_candidates

    def rec_refine(feats, anchors, *a, **kw):
        out = refine(feats, anchors, *a, **kw)
        calls["refine_in"].append(np.asarray(anchors).reshape(-1, 8, 3))
        calls["refine_out"].append(out.reshape(-1, 8, 3))
        return out

    def rec_simulate(scene, poses, config):
        out = simulate(scene, poses, config)
        calls["proj_in"].append(np.asarray(poses))
        calls["proj_out"].append(out[:, 5::5, :3])
        calls["proj_token"] += [scene.token] * len(poses)
        return out

    build = search_mod.build_groups

    def rec_build(*a, **kw):
        groups, inf, failed = build(*a, **kw)
        for g in groups:
            pdm = np.array([n.startswith("pdm") for n in g.anchors.names])
            calls["anchors_pdm"].append(g.anchors.poses[pdm])
            calls["anchors_map"].append(g.anchors.poses[~pdm])
        return groups, inf, failed

    calls["anchors_pdm"], calls["anchors_map"] = [], []
    import fte_pipeline.planner.expand_stage as es
    es.build_groups = rec_build
    planner.refine_features = rec_refine
    search_mod.simulate_candidates = rec_simulate
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    frame, stats, _, _ = run_sampler("search", planner, scenes, challenging, run, 0, overrides, {k: json.loads(v) for k, v in (item.split('=', 1) for item in args.select)})
    print(figures("search", frame, scenes, challenging, stats))
    print(f"# {len(scenes)} scenes, {len(challenging)} challenging; |lat acc| m/s^2 p50 p90 p99 (per waypoint)")
    cand = frame[frame.kind != "human"]
    kept = cand[cand.selected]
    human = frame[frame.kind == "human"].set_index("token")
    P = lambda f: np.stack(f.poses.to_numpy()).reshape(-1, 8, 3)  # noqa: E731
    hl, kl, cl = lat(P(human)), lat(P(kept)), lat(P(cand))
    print("## stages (all samples)")
    row("human", hl)
    row("all scored samples (after projection)", cl)
    row("kept", kl)
    row("kept, heading from xy path", path_lat(P(kept)))
    row("human, heading from xy path", path_lat(P(human)))
    r0 = frame[(frame.kind != "human") & (frame["round"] == 0)]
    pdm = r0[r0.parent.str.startswith("anchor:pdm")]
    row("round-0 samples from PDM-Closed anchors", lat(P(pdm)))
    row("round-0 samples from map anchors", lat(P(r0[~r0.parent.str.startswith("anchor:pdm")])))
    if calls["refine_in"]:
        rin, rout = np.concatenate(calls["refine_in"]), np.concatenate(calls["refine_out"])
        row("planner input (anchors / perturbed parents)", lat(rin))
        row("planner raw output", lat(rout))
        row("planner raw output, heading from xy", path_lat(rout))
        from fte_pipeline.planner.interface import polynomial_projection
        smooth = rin + np.einsum("ij,kjc->kic", polynomial_projection(3), rout - rin)
        row("smoothed residual (before retime)", lat(smooth))
        row("smoothed residual, heading from xy", path_lat(smooth))
        a = np.concatenate(calls["anchors_pdm"])
        row("anchors: PDM-Closed proposals", lat(a))
        row("anchors: map", lat(np.concatenate(calls["anchors_map"])))
    pin, pout = np.concatenate(calls["proj_in"]), np.concatenate(calls["proj_out"])
    row("projection input (smoothed + retimed)", lat(pin))
    row("projection output", lat(pout))
    row("projection input, heading from xy", path_lat(pin))
    # kept samples: their pre-projection version (match the projected poses within the scene)
    tok = np.array(calls["proj_token"], dtype=object)
    pre = []
    for t, pz in zip(kept.token, P(kept)):
        idx = np.flatnonzero(tok == t)
        d = np.abs(pout[idx] - pz).max(axis=(1, 2))
        pre.append(pin[idx[np.argmin(d)]])
    pre = np.stack(pre)
    row("kept, before projection", lat(pre))
    row("kept, before projection, heading from xy", path_lat(pre))
    print("## kept split")
    for name, col in (("kind", kept.kind), ("intent", kept.kind + ":" + kept.intent), ("round", kept["round"].astype(str))):
        for v in sorted(col.unique()):
            m = (col == v).to_numpy()
            row(f"{name}={v}", kl[m], int(m.sum()))
    parent_of = dict(zip(cand.candidate_id, cand.parent))

    def root(cid: str) -> str:
        p = parent_of.get(cid, "")
        while p and not p.startswith("anchor:"):
            p = parent_of.get(p, "")
        return anchor_path_kind(p[len("anchor:"):]) if p else "?"

    roots = np.array([root(c) for c in kept.candidate_id])
    along = set(overrides.get("search_along_path", ExpandConfig().search_along_path))
    for v in sorted(set(roots)):
        m = roots == v
        row(f"root anchor path={v}{' (path kept)' if v in along else ''}", kl[m], int(m.sum()))
    cand_roots = np.array([root(c) for c in cand.candidate_id])
    for v in sorted(set(cand_roots)):
        m = cand_roots == v
        reason = cand.drop_reason[m].str.replace(r"near_selected:.*", "near_selected", regex=True)
        print(f"candidates rooted at {v}: {int(m.sum())}, why not kept: {reason.replace('', 'kept').value_counts().to_dict()}")
    by_id = cand.set_index("candidate_id")
    for v in sorted(along):
        m = (cand_roots == v) & cand.drop_reason.str.startswith("near_selected").to_numpy()
        pruner = cand.drop_reason[m].str.slice(len("near_selected:"))
        pr = np.array([root(c) for c in pruner])
        dp = by_id.pdms.reindex(pruner).to_numpy() - cand.pdms[m].to_numpy()
        print(f"path-kept {v} pruned by a kept sample rooted at: {dict(zip(*np.unique(pr, return_counts=True)))}; "
              f"pruner's PDMS higher in {(dp > 0).mean():.2f}, equal {(dp == 0).mean():.2f}")
    par = np.where(kept.parent.str.startswith("anchor:pdm"), "anchor:pdm", np.where(kept.parent.str.startswith("anchor:"), "anchor:map", "child"))
    for v in sorted(set(par)):
        row(f"parent={v}", kl[par == v], int((par == v).sum()))
    speed = np.linalg.norm(np.diff(np.concatenate([np.zeros((len(kl), 1, 2)), P(kept)[:, :, :2]], axis=1), axis=1), axis=2) / 0.5
    for lo, hi in ((0, 3), (3, 8), (8, 12), (12, 16), (16, 40)):
        m = (speed >= lo) & (speed < hi)
        row(f"waypoint speed [{lo},{hi}) m/s", kl[m])
    for w in range(8):
        row(f"waypoint t={0.5 * (w + 1):.1f} s  kept / human", kl[:, w], None)
        row("                                   human", hl[:, w])
    print("## like with like: per kept sample, its scene's human")
    own_human = human.loc[kept.token]
    hl_k = lat(P(own_human))
    row("human of each kept sample's scene", hl_k)
    straight_h = hl.max(axis=1) < 0.5
    sh = dict(zip(human.index, straight_h))
    m = np.array([sh[t] for t in kept.token])
    row("kept, human drives straight (peak < 0.5)", kl[m], int(m.sum()))
    row("kept, human turns (peak >= 0.5)", kl[~m], int((~m).sum()))
    kept_along = np.isin(roots, list(along))
    for name, sel in (("straight", m), ("turns", ~m)):
        row(f"  human {name}: path-kept (root anchor kind)", kl[sel & kept_along], int((sel & kept_along).sum()))
        row(f"  human {name}: planner-bent (other kinds)", kl[sel & ~kept_along], int((sel & ~kept_along).sum()))
    # geometry: a kept sample within LATERAL_SAME_M of the human's own path at every waypoint is a speed variant
    # of the human's line; farther, it is laterally distinct
    off = np.array([_off_human_path(by_scene[t], pz) for t, pz in zip(kept.token, P(kept))])
    same = off <= LATERAL_SAME_M
    for name, sel in (("straight", m), ("turns", ~m)):
        row(f"  human {name}: on the human's line (<= {LATERAL_SAME_M} m)", kl[sel & same], int((sel & same).sum()))
        row(f"  human {name}: laterally distinct", kl[sel & ~same], int((sel & ~same).sum()))
    row("humans that drive straight", hl[straight_h], int(straight_h.sum()))
    row("humans that turn", hl[~straight_h], int((~straight_h).sum()))
    diff = kl.max(axis=1) - hl_k.max(axis=1)
    print(f"kept peak - own human's peak: p10/p50/p90 {np.percentile(diff, [10, 50, 90]).round(2).tolist()}; share above human +0.5: {(diff > 0.5).mean():.2f}")
    ends = P(kept)[:, -1, :2] - P(own_human)[:, -1, :2]
    print(f"kept |end - human end| p50 {np.percentile(np.linalg.norm(ends, axis=1), 50):.2f} m")
    # the passing pool the select stage's diversity pass chooses from
    ok = (cand.pdms > 0.95) & (cand.pdms >= cand.token.map(human.pdms))
    row("passing pool (before diversity)", lat(P(cand[ok])))
    print(f"passing pool pdms == 1.0 share: {(cand[ok].pdms == 1.0).mean():.2f}; kept pdms==1: {(kept.pdms == 1.0).mean():.2f}")


if __name__ == "__main__":
    main()
