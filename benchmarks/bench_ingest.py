"""Ingest all of ../shared/data (every source adapter that is installed) into a temporary run.

Prints the scene count per source, the wall time and the peak resident memory; the last line is
``scenes=<int> seconds=<float> peak_rss_mb=<float>``.

    .venv/bin/python benchmarks/bench_ingest.py [--data ../shared/data] [--workers 1]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

from fte_pipeline.runner.executor import run_stage
from fte_pipeline.sources.registry import get_adapter

REPO = Path(__file__).resolve().parents[1]
#: source type -> folder below the data root.
LAYOUT = {
    "av2": "av2/sensor",
    "av2_motion": "av2/motion_forecasting",
    "scenarionet": "nuscenes_mini_scenarionet",
}


def available_sources(data: Path) -> list[dict]:
    sources = []
    for kind, sub in LAYOUT.items():
        if not (data / sub).is_dir():
            print(f"skip {kind}: {data / sub} not found")
            continue
        try:
            get_adapter(kind)
        except ImportError as exc:
            print(f"skip {kind}: adapter not installed ({exc})")
            continue
        sources.append({"type": kind, "root": str(data / sub)})
    return sources


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    sources = available_sources(args.data)
    if not sources:
        print(f"no source data below {args.data}", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory(prefix="bench_ingest_") as tmp:
        start = time.perf_counter()
        manifest = run_stage("ingest", Path(tmp) / "run", {"sources": sources}, workers=args.workers, show_progress=False)
        seconds = time.perf_counter() - start
        shard_mb = sum(p.stat().st_size for p in (Path(tmp) / "run" / "ingest").glob("scenes-*.parquet")) / 2**20
    peak_kb = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    summary = manifest.get("summary", {})
    print("scenes per source:", json.dumps(summary.get("scenes_per_source", {}), sort_keys=True))
    print(f"status={manifest['status']} shards={manifest['num_tasks']} skipped_items={manifest['num_failures']} shard_size_mb={shard_mb:.1f}")
    print(f"scenes={manifest['num_rows']} seconds={seconds:.2f} peak_rss_mb={peak_kb / 1024:.1f}")
    return 0 if manifest["status"] == "complete" else 1


if __name__ == "__main__":
    sys.exit(main())
