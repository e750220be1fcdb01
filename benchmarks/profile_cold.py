"""Where a cold scorer call's time goes: exclusive wall time per part, per scene.

``python benchmarks/profile_cold.py [--run NAME | --scenes PATH ...] [--core N]`` scores every scene's 64
``bench_scorer`` candidates once cold (per-scene caches cleared first; a first pass compiles and warms
up) with the main per-scene parts wrapped in ``perf_counter`` timers; a part's time excludes the wrapped
parts it calls. Also sums ``time.thread_time()`` of the cold call and the best of 7 warm K = 64 calls
per scene (steadier than wall clock on a shared machine) into CPU rates in the last line.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ["OPENBLAS_NUM_THREADS"] = "1"
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_scorer import perturbed_candidates, pin_to_one_core, scene_shard_paths  # noqa: E402

#: (module, attribute, label) of the timed parts.
PARTS = (
    ("api", "build_context", "build_context (rest: lane sets, ring assembly, index construction)"),
    ("map_index.PolygonIndex", "from_rings", "PolygonIndex.from_rings (rest)"),
    ("map_index", "_rasterize", "map-index rasterisation"),
    ("context", "build_forecast", "PDM-Closed forecast"),
    ("context", "build_observation", "observations (v1.1 + HEAD)"),
    ("context", "_red_lights", "red lights"),
    ("context", "starting_lane_speed_limit", "speed limit"),
    ("context", "history_states", "history states"),
    ("context", "route_lane_set", "route lane set"),
    ("context.PolylineIndex", "build", "centerline index"),
    ("pdm_closed", "proposal_paths", "PDM-Closed proposal paths"),
    ("pdm_closed", "_objects", "PDM-Closed objects"),
    ("pdm_closed", "_corridor_objects", "PDM-Closed corridor objects"),
    ("pdm_closed", "_unroll", "PDM-Closed IDM stepping (rest of _unroll)"),
    ("pdm_closed", "pdm_closed_paths", "PDM-Closed rest (proposal scoring)"),
    ("fused", "kernel_args", "kernel arguments"),
    ("fused", "raw_of_references", "proposal + baseline rollouts"),
    ("fused", "raw_of_poses", "the candidates' fused pass"),
    ("api", "score_columns", "score_columns rest (checks, baselines, columns)"),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run")
    parser.add_argument("--runs-root", default="runs")
    parser.add_argument("--scenes", nargs="+")
    parser.add_argument("--core", type=int)
    args = parser.parse_args(argv)
    paths = scene_shard_paths(args, "profile_cold")
    pin_to_one_core(args.core)
    import importlib

    from fte_pipeline.scene.io import read_scenes
    from fte_pipeline.scoring import api

    totals: dict[str, float] = {}
    stack: list[float] = []
    timing = [True]  # off during the warm calls

    def timed(fn, label):
        def wrapper(*a, **k):
            if not timing[0]:
                return fn(*a, **k)
            stack.append(0.0)
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                dt = time.perf_counter() - t0
                inner = stack.pop()
                totals[label] = totals.get(label, 0.0) + dt - inner
                if stack:
                    stack[-1] += dt
        return wrapper

    for where, name, label in PARTS:
        module, _, cls = where.partition(".")
        owner = importlib.import_module(f"fte_pipeline.scoring.{module}")
        owner = getattr(owner, cls) if cls else owner
        wrapped = timed(getattr(owner, name), label)  # a classmethod comes bound to its class
        setattr(owner, name, staticmethod(wrapped) if cls else wrapped)
    config = api.ScorerConfig()
    items = [(s, perturbed_candidates(s, 64, 0)) for p in paths for s in read_scenes(p)]

    def run() -> tuple[float, float, int]:
        api.forget_scenes()
        cold = warm = 0.0
        n = 0
        for scene, cands in items:
            t0 = time.thread_time()
            try:
                api.score_columns(scene, cands, config=config)
            except api.ScoringInputError:
                continue
            cold += time.thread_time() - t0
            best = float("inf")
            timing[0] = False
            for _ in range(7):
                t1 = time.thread_time()
                api.score_columns(scene, cands, config=config)
                best = min(best, time.thread_time() - t1)
            timing[0] = True
            warm += best
            n += 1
        return cold, warm, n

    run()
    totals.clear()
    cold, warm, n = run()
    whole = sum(totals.values())
    print(f"profile_cold: {n} scenes, K=64; cold call {1e3 * cold / n:.2f} ms CPU, {1e3 * whole / n:.2f} ms wall "
          f"per scene; exclusive wall time per part:")
    for label, v in sorted(totals.items(), key=lambda kv: -kv[1]):
        print(f"{1e3 * v / n:7.3f} ms  {100 * v / whole:4.1f} %  {label}")
    print(f"cold_cpu_traj_per_s={64 * n / cold:.1f} warm_cpu_traj_per_s={64 * n / warm:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
