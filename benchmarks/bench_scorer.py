"""Scorer throughput on one CPU core: 64 candidates per scene for every bundled scene.

Scenes: ``--run NAME`` reads ``<runs-root>/NAME/ingest``; ``--scenes PATH ...`` reads scene shards; by
default the bundled sample (``stages/ingest.yaml``: data/sample) is ingested into a temporary run.
Candidates per scene: the logged GT plus 63 realistic perturbations of it (speed scaling, smooth lateral
offsets up to about a lane, braking, constant velocity), deterministic per scene token.

Per scene, the end-to-end call ``score_columns(scene, candidates)`` (the array API the reward server and
the ``score`` stage call) is timed cold (it builds the scene's map indices and observation, plans the
PDM-Closed reference and scores the human GT for the penalty filter, then scores all 64). The same call is
timed again warm (the scorer caches those per-scene structures: scoring only), then once more through the
DataFrame wrapper ``score_trajectories`` (printed, not in the last line), and the PDM-Closed planner
(``pdm_closed_paths``) alone. Peak RSS is printed against the number of scenes processed.

Warm calls of K = 8 and K = 1 (the first 8 / 1 candidates, per-scene structures cached: the RL reward
server's ``/score_group`` and ``/score`` shapes) are timed too, ``--repeats`` times per scene. Then the
``score`` stage is timed over a demo-sized run (``--stage-run NAME``: a run under ``--runs-root`` with
completed ingest and expand, copied to a temporary folder; by default the bundled sample's ingest plus
filter, a 1-epoch train-planner and expand with their defaults, built in a temporary run first and not
timed): rows (candidates + one human row per scene) per second of the stage's shards.

Before it, the CPU-time rates of the cold and of the warm K = 64 calls are printed (``process_time``: steadier
than the wall clock when the core is shared). The LAST line is ``traj_per_s=<warm K=64>
cold_traj_per_s=<cold K=64> k8_traj_per_s=<warm K=8> k1_ms=<warm K=1 ms per call>
stage_rows_per_s=<fte score on the demo-sized run> human_pdms_mean=<float>``.
``traj_per_s`` follows the cost model of the official numbers it is compared with (about 62 ms per
trajectory *plus* about 0.3 s per scene for the PDM-Closed reference, i.e. NAVSIM's metric cache built once
per scene): candidate trajectories per second with the per-scene structures (map indices, observation,
PDM-Closed, human baseline) built. ``cold_traj_per_s`` is the cold end-to-end rate (first sight of a scene,
everything included), the rate of a single pass over unseen scenes. The process's first scorer call also
loads every cached numba kernel from disk (about 0.5 - 0.7 s once per process, whichever scene it scores:
``benchmarks/first_score.py`` measures it after an install): it is made, timed and printed before the timed
loop, on the first scene, whose per-scene structures are then dropped (``forget_scenes``), so the per-scene
rates do not carry it.
"""

from __future__ import annotations

import argparse
import os
import sys

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ[_var] = "1"

import atexit  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import zlib  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fte_pipeline.geometry.se2 import wrap_angle  # noqa: E402
from fte_pipeline.scene.datatypes import EGO_FUTURE_TIMES, Scene  # noqa: E402
from fte_pipeline.scene.io import read_scene_tokens, read_scenes  # noqa: E402

K = 64


def pin_to_one_core(core: int | None) -> int:
    """Restricts this process to one CPU core (default: the first allowed one); returns it."""
    allowed = sorted(os.sched_getaffinity(0))
    chosen = allowed[0] if core is None else core
    os.sched_setaffinity(0, {chosen})
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    return chosen


def _resample_along(gt: np.ndarray, arc: np.ndarray) -> np.ndarray:
    """(8, 2) points at arc lengths ``arc`` along [origin + gt] (extrapolated straight past the end)."""
    pts = np.vstack([[0.0, 0.0], gt[:, :2]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    end_dir = np.array([np.cos(gt[-1, 2]), np.sin(gt[-1, 2])])
    x = np.interp(arc, cum, pts[:, 0]) + np.maximum(arc - cum[-1], 0.0) * end_dir[0]
    y = np.interp(arc, cum, pts[:, 1]) + np.maximum(arc - cum[-1], 0.0) * end_dir[1]
    return np.stack([x, y], axis=-1)


def _with_headings(xy: np.ndarray, fallback: float) -> np.ndarray:
    """(8, 3) from (8, 2) positions, heading = direction of travel (``fallback`` when not moving)."""
    d = np.diff(np.vstack([[0.0, 0.0], xy]), axis=0)
    moving = np.linalg.norm(d, axis=1) > 0.05
    heading = np.where(moving, np.arctan2(d[:, 1], d[:, 0]), np.nan)
    last = fallback
    for i in range(len(heading)):
        last = heading[i] = last if np.isnan(heading[i]) else heading[i]
    return np.concatenate([xy, wrap_angle(heading)[:, None]], axis=1)


def perturbed_candidates(scene: Scene, k: int = K, seed: int = 0) -> np.ndarray:
    """(k, 8, 3): the GT first, then k - 1 perturbations (deterministic per token and seed)."""
    rng = np.random.default_rng([seed, zlib.crc32(scene.token.encode())])
    gt = scene.ego.future_poses.astype(np.float64)
    t = EGO_FUTURE_TIMES
    pts = np.vstack([[0.0, 0.0], gt[:, :2]])
    arc_gt = np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))
    v0 = float(np.hypot(*scene.ego.velocity))
    out = [gt]
    for i in range(k - 1):
        mode = i % 4
        if mode == 0:  # faster / slower along the same path
            arc = arc_gt * rng.uniform(0.6, 1.35)
        elif mode == 1:  # constant acceleration from the current speed
            arc = np.maximum(v0 * t + 0.5 * rng.uniform(-3.0, 2.0) * t**2, 0.0)
            arc = np.maximum.accumulate(arc)
        elif mode == 2:  # braking to a stop
            decel = rng.uniform(1.0, 5.0)
            stop = v0 / decel if decel > 0 else np.inf
            tt = np.minimum(t, stop)
            arc = v0 * tt - 0.5 * decel * tt**2
        else:  # GT speed profile with noise
            arc = np.maximum.accumulate(np.maximum(arc_gt * (1 + rng.normal(0, 0.05)) + rng.normal(0, 0.3, 8).cumsum() * 0.2, 0))
        xy = _resample_along(gt, arc)
        # a smooth lateral shift over the travelled distance (a lane change needs ~15 m of travel)
        u = arc / max(float(arc[-1]), 1e-6)
        amplitude = np.clip(rng.normal(0.0, 1.3), -4.0, 4.0) * min(1.0, float(arc[-1]) / 15.0)
        lateral = amplitude * (3 * u**2 - 2 * u**3)
        normal_heading = np.interp(arc, np.concatenate([[0.0], arc_gt]), np.concatenate([[0.0], gt[:, 2]])) + np.pi / 2
        xy = xy + lateral[:, None] * np.stack([np.cos(normal_heading), np.sin(normal_heading)], axis=-1)
        out.append(_with_headings(xy, float(gt[0, 2]) if arc[-1] < 0.05 else 0.0))
    return np.stack(out)


def scene_shard_paths(args, tool: str = "bench_scorer") -> list[Path]:
    """Scene shards from ``--scenes``, else the completed ingest of ``--run``, else a fresh ingest of the bundled
    sample into a temporary folder; ``tool`` names the benchmark in error messages."""
    from fte_pipeline.runner.executor import run_stage
    from fte_pipeline.runner.manifest import completed_outputs

    if args.scenes:
        return [Path(p) for p in args.scenes]
    if args.run:
        outputs = completed_outputs(Path(args.runs_root) / args.run / "ingest")
        if outputs is None:
            sys.exit(f"{tool}: {Path(args.runs_root) / args.run / 'ingest'} has no completed ingest stage")
        return outputs
    tmp = Path(tempfile.mkdtemp(prefix=f"{tool}_"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    manifest = run_stage("ingest", tmp / "run", show_progress=False)
    return completed_outputs(tmp / "run" / "ingest") or sys.exit(f"{tool}: ingest failed: {manifest['status']}")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="read scenes from <runs-root>/<run>/ingest instead of ingesting the sample")
    parser.add_argument("--runs-root", default="runs")
    parser.add_argument("--scenes", nargs="+", help="scene shard files")
    parser.add_argument("--k", type=int, default=K, help="candidates per scene, GT included (default 64)")
    parser.add_argument("--core", type=int, help="CPU core to pin to (default: the first allowed)")
    parser.add_argument("--max-scenes", type=int, default=0, help="stop after this many scenes (0 = all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache-size", type=int, help="ScorerConfig.pdm_cache_size (scenes whose structures are cached)")
    parser.add_argument("--repeats", type=int, default=5, help="warm K=8 / K=1 calls timed per scene")
    parser.add_argument("--stage-run", help="time the score stage on <runs-root>/<stage-run> (ingest + expand done)")
    parser.add_argument("--no-stage", action="store_true", help="skip the score-stage timing (stage_rows_per_s=nan)")
    args = parser.parse_args(argv)

    paths = scene_shard_paths(args)
    core = pin_to_one_core(args.core)
    from fte_pipeline.scoring.api import ScorerConfig, ScoringInputError, scene_context, score_columns, score_trajectories
    from fte_pipeline.scoring.pdm_closed import pdm_closed_paths

    config = ScorerConfig() if args.cache_size is None else ScorerConfig(pdm_cache_size=args.cache_size)

    total = sum(len(read_scene_tokens(p)) for p in paths)
    print(f"bench_scorer: {total} scenes in {len(paths)} shards, K={args.k} candidates/scene, pinned to core {core}")
    print(f"process start-up, not in the rates: {1e3 * first_call_s(paths, args, config):.1f} ms for the first scorer call")
    full_s, ref_s, score_s, human, rss = [], [], [], [], []
    k8_s, k1_s, frame_s = [], [], []
    full_cpu = warm_cpu = 0.0
    skipped: list[str] = []
    done = 0
    for path in paths:
        for scene in read_scenes(path):
            if args.max_scenes and done + len(skipped) >= args.max_scenes:
                break
            cands = perturbed_candidates(scene, args.k, args.seed)
            try:
                t0, c0 = time.perf_counter(), time.process_time()
                table = score_columns(scene, cands, config=config)  # cold: context + PDM-Closed + scoring
                t1 = time.perf_counter()
                c1 = time.process_time()  # the cold call's end, the warm call's start
                full_cpu += c1 - c0
            except ScoringInputError as exc:
                skipped.append(f"{scene.token}: {exc}")
                continue
            score_columns(scene, cands, config=config)  # warm: per-scene structures cached
            t2 = time.perf_counter()
            warm_cpu += time.process_time() - c1
            score_trajectories(scene, cands, config=config)  # warm, as a DataFrame
            frame_s.append(time.perf_counter() - t2)
            for part, out in ((cands[:8], k8_s), (cands[:1], k1_s)):  # warm RL-server shapes
                tk = time.perf_counter()
                for _ in range(args.repeats):
                    score_columns(scene, part, config=config)
                out.append((time.perf_counter() - tk) / args.repeats)
            t2b = time.perf_counter()
            pdm_closed_paths(scene_context(scene, config), config)  # the PDM-Closed planner alone
            t3 = time.perf_counter()
            full_s.append(t1 - t0)
            score_s.append(t2 - t1)
            ref_s.append(t3 - t2b)
            human.append(float(table["pdms"][0]))
            done += 1
            if done & (done - 1) == 0 or done == total:
                rss.append((done, peak_rss_mb()))
    if not full_s:
        print("bench_scorer: no scene could be scored")
        return 1
    if rss[-1][0] != done:
        rss.append((done, peak_rss_mb()))
    ms = lambda xs: f"median {1e3 * statistics.median(xs):.1f} ms, mean {1e3 * statistics.fmean(xs):.1f} ms"  # noqa: E731
    print(f"end-to-end per scene ({args.k} candidates, cold: indices + PDM-Closed + scoring): {ms(full_s)}")
    print(f"PDM-Closed planner per scene: {ms(ref_s)}")
    print(f"scoring only per scene (per-scene structures and reference cached): {ms(score_s)} -> {args.k * done / sum(score_s):.0f} traj/s")
    print(f"the same through the DataFrame wrapper score_trajectories: {ms(frame_s)} -> {args.k * done / sum(frame_s):.0f} traj/s")
    for n, mb in rss:
        print(f"peak RSS after {n:4d} scenes: {mb:.1f} MB")
    for s in skipped:
        print(f"skipped {s}")
    cold_traj_per_s = args.k * done / sum(full_s)
    traj_per_s = args.k * done / sum(score_s)
    print(f"end-to-end CPU time: {1e3 * full_cpu / done:.1f} ms per scene -> {args.k * done / full_cpu:.1f} traj per CPU-second "
          f"(wall-clock rate below; they differ when the core is shared)")
    print(f"warm K={args.k} CPU time: {1e3 * warm_cpu / done:.2f} ms per scene -> {args.k * done / warm_cpu:.1f} traj per "
          f"CPU-second (traj_per_s below is the same calls' wall clock: lower when the core is shared or the VM slow)")
    print(f"pdm_cache_size={config.pdm_cache_size}")
    build_ms = 1e3 * (sum(full_s) - sum(score_s)) / done
    k8_traj_per_s = 8 * done / sum(k8_s)
    k1_ms = 1e3 * statistics.fmean(k1_s)
    print(f"warm K=8 call: median {1e3 * statistics.median(k8_s):.3f} ms; warm K=1 call: median {1e3 * statistics.median(k1_s):.3f} ms")
    print(f"per_scene_build_ms={build_ms:.2f} scenes={done}")
    stage_rows_per_s = float("nan") if args.no_stage else stage_rate(args, paths)
    print(
        f"traj_per_s={traj_per_s:.1f} cold_traj_per_s={cold_traj_per_s:.1f} k8_traj_per_s={k8_traj_per_s:.1f} "
        f"k1_ms={k1_ms:.3f} stage_rows_per_s={stage_rows_per_s:.1f} human_pdms_mean={float(np.mean(human)):.4f}"
    )
    return 0


def first_call_s(paths: list[Path], args, config) -> float:
    """Wall seconds of the process's first ``score_columns`` call (the first scene scorable: cached kernels loaded
    from disk, its structures built), whose per-scene structures are dropped afterwards."""
    from fte_pipeline.scoring.api import ScoringInputError, forget_scenes, score_columns

    for path in paths:
        for scene in read_scenes(path):
            t0 = time.perf_counter()
            try:
                score_columns(scene, perturbed_candidates(scene, args.k, args.seed), config=config)
            except ScoringInputError:
                continue
            forget_scenes([scene.token])
            return time.perf_counter() - t0
    return float("nan")


def stage_rate(args, scene_paths: list[Path]) -> float:
    """Rows per second (wall clock) of the ``score`` stage on a demo-sized run (see the module docstring)."""
    from fte_pipeline.runner.executor import run_stage

    tmp = Path(tempfile.mkdtemp(prefix="bench_scorer_stage_"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    run = tmp / "run"
    if args.stage_run:
        src = Path(args.runs_root) / args.stage_run
        for stage in ("ingest", "expand"):
            shutil.copytree(src / stage, run / stage)
    else:
        shutil.copytree(scene_paths[0].parent, run / "ingest")
        run_stage("filter", run, show_progress=False)
        run_stage("train-planner", run, {"epochs": 1}, show_progress=False)
        run_stage("expand", run, show_progress=False)
    t0 = time.perf_counter()
    manifest = run_stage("score", run, show_progress=False)
    wall = time.perf_counter() - t0
    rows = int(manifest["num_rows"])
    print(f"score stage: status={manifest['status']} rows={rows} wall={wall:.2f} s")
    return rows / wall


if __name__ == "__main__":
    raise SystemExit(main())
