"""Ingest cost of the navsim source per 1,000 scenes, on the NAVSIM fixtures built from the bundled nuScenes scenes.

Builds the fixture tree (tests/navsim_fixtures.py: 2 OpenScene logs, 2 nuPlan-layout GeoPackages), copies
each log ``--copies`` times under new log names (tokens re-hashed, same geometry) so the run has many
logs over the two maps, and ingests them with a navtrain-like scene filter (4 + 10 frames, every frame).
Prints the scene count, wall time, peak resident memory and the cost per 1,000 scenes; the last line is
``scenes=<int> seconds=<float> s_per_1000=<float> peak_rss_mb=<float>``.

    .venv/bin/python benchmarks/bench_navsim_ingest.py [--copies 10] [--workers 1]
"""

from __future__ import annotations

import argparse
import hashlib
import resource
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from navsim_fixtures import build_navsim_fixture, write_log  # noqa: E402

from fte_pipeline.runner.executor import run_stage  # noqa: E402
from fte_pipeline.sources.navsim_log import read_log  # noqa: E402

FILTER = "num_history_frames: 4\nnum_future_frames: 10\nframe_interval: 1\nhas_route: true\n"


def _renamed(frames: list[dict], suffix: str) -> list[dict]:
    """The log's frames under a new log name with fresh 16-hex tokens (same poses, boxes, map)."""
    out = []
    for f in frames:
        g = dict(f)
        g["token"] = hashlib.sha256(f"{f['token']}/{suffix}".encode()).hexdigest()[:16]
        g["log_name"] = f"{f['log_name']}-{suffix}"
        out.append(g)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=10, help="copies of each fixture log")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_navsim_") as tmp:
        fixture = build_navsim_fixture(Path(tmp) / "data")
        logs = Path(tmp) / "navsim_logs" / "trainval"
        for log in fixture.logs:
            frames = read_log(log)
            for k in range(args.copies):
                write_log(logs / f"{log.stem}-{k:03d}.pkl", _renamed(frames, f"{k:03d}"))
        (Path(tmp) / "filter.yaml").write_text(FILTER)
        options = {"sources": [f"navsim:{logs}"], "navsim_maps_root": str(fixture.maps_root),
                   "navsim_scene_filter": str(Path(tmp) / "filter.yaml")}
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        start = time.perf_counter()
        manifest = run_stage("ingest", Path(tmp) / "run", options, workers=args.workers, show_progress=False)
        seconds = time.perf_counter() - start
    peak_kb = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    scenes = int(manifest["num_rows"])
    print(f"logs={2 * args.copies} scenes={scenes} failures={manifest['num_failures']} (peak RSS before ingest {before / 1024:.0f} MB)")
    print(f"scenes={scenes} seconds={seconds:.1f} s_per_1000={1000 * seconds / max(scenes, 1):.1f} peak_rss_mb={peak_kb / 1024:.0f}")
    return 0 if manifest["status"] == "complete" else 1


if __name__ == "__main__":
    raise SystemExit(main())
