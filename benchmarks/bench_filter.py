"""Throughput of the default (heuristic) filter backend and of the VLM BEV raster on the bundled sample.

Ingests the bundled sample (the ingest stage's default sources, or ``--sources``) into a temporary run,
runs ``fte filter`` (default config) through the stage runner, then times the rules alone (answer + parse)
and the BEV raster over the decoded scenes. Prints one JSON object; the last line is
``scenes=<int> flagged=<int> flagged_fraction=<float> stage_scenes_per_s=<float> rules_scenes_per_s=<float> bev_scenes_per_s=<float>``.

With ``--pictures DIR`` it also writes a few flagged and unflagged examples: the VLM BEV raster
(``<token>_bev.png``), the pseudo front view (``<token>_front.png``) and, when the scene has one, its
camera image (``<token>_camera.png``, downscaled).

    .venv/bin/python benchmarks/bench_filter.py [--repeat 5] [--pictures docs/images]
"""

from __future__ import annotations

import argparse
import io
import json
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq
from PIL import Image

from fte_pipeline.filter.bev_view import bev_png
from fte_pipeline.filter.front_view import front_png
from fte_pipeline.filter.heuristic import heuristic_answer
from fte_pipeline.filter.parse import parse_answer
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.io import read_scenes


def _save_camera(jpeg: bytes, path: Path, width: int = 480) -> None:
    with Image.open(io.BytesIO(jpeg)) as im:
        im = im.convert("RGB")
        im = im.resize((width, round(im.height * width / im.width)), Image.BICUBIC)
        im.save(path, format="PNG", optimize=True)


def _pick_examples(rows: list[dict], per_class: int) -> list[dict]:
    """Up to ``per_class`` flagged and unflagged rows: camera scenes first, then one per log, then any."""
    picked = []
    for flag in (True, False):
        candidates = sorted((r for r in rows if r["challenging"] is flag), key=lambda r: (not r["has_camera"], r["shard"], r["token"]))
        chosen, logs = [], set()
        for r in candidates:
            if r["log"] not in logs and len(chosen) < per_class:
                chosen.append(r)
                logs.add(r["log"])
        chosen += [r for r in candidates if r not in chosen][: per_class - len(chosen)]
        picked += chosen
    return picked


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sources", nargs="*", default=None, help="ingest sources as type:root (default: stages/ingest.yaml)")
    ap.add_argument("--repeat", type=int, default=5, help="passes over the scenes when timing the rules and the raster")
    ap.add_argument("--pictures", type=Path, default=None, help="folder for example pictures (flagged / unflagged)")
    ap.add_argument("--per-class", type=int, default=3, help="examples per class with --pictures")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench-filter-") as tmp:
        run = Path(tmp) / "run"
        run_stage("ingest", run, {"sources": args.sources} if args.sources else None, show_progress=False)
        start = time.perf_counter()
        manifest = run_stage("filter", run, show_progress=False)
        stage_s = time.perf_counter() - start
        shards = sorted((run / "ingest").glob("scenes-*.parquet"))
        scenes = [s for path in shards for s in read_scenes(path)]
        rows = []
        for i, path in enumerate(sorted((run / "filter").glob("filter-*.parquet"))):
            for r in pq.read_table(path).to_pylist():
                rows.append({**r, "shard": i})
        by_token = {s.token: s for s in scenes}
        for r in rows:
            r["has_camera"] = by_token[r["token"]].camera is not None
            r["source"] = by_token[r["token"]].source
            r["log"] = by_token[r["token"]].log_id

        start = time.perf_counter()
        for _ in range(args.repeat):
            for scene in scenes:
                parse_answer(heuristic_answer(scene))
        rules_s = time.perf_counter() - start
        start = time.perf_counter()
        for _ in range(args.repeat):
            for scene in scenes:
                bev_png(scene)
        bev_s = time.perf_counter() - start
        start = time.perf_counter()
        for scene in scenes:
            front_png(scene)
        front_s = time.perf_counter() - start

        examples = []
        if args.pictures:
            args.pictures.mkdir(parents=True, exist_ok=True)
            for r in _pick_examples(rows, args.per_class):
                scene = by_token[r["token"]]
                files = [f"{r['token']}_bev.png", f"{r['token']}_front.png"]
                (args.pictures / files[0]).write_bytes(bev_png(scene))
                (args.pictures / files[1]).write_bytes(front_png(scene))
                if scene.camera is not None:
                    files.append(f"{r['token']}_camera.png")
                    _save_camera(scene.camera.jpeg, args.pictures / files[-1])
                examples.append({
                    "token": r["token"], "source": r["source"], "challenging": r["challenging"], "intents": r["intents"],
                    "answer": r["raw_response"], "files": files,
                })

    n = len(scenes)
    summary = manifest["filter_summary"]
    result = {
        "scenes": n,
        "sources": {src: sum(1 for r in rows if r["source"] == src) for src in sorted({r["source"] for r in rows})},
        "flagged": summary["flagged"],
        "flagged_fraction": summary["flagged_fraction"],
        "flagged_by_source": {
            src: sum(1 for r in rows if r["source"] == src and r["challenging"]) for src in sorted({r["source"] for r in rows})
        },
        "paper_flagged_fraction": summary["paper_flagged_fraction"],
        "intent_counts": summary["intent_counts"],
        "stage_seconds": round(stage_s, 3),
        "stage_scenes_per_s": round(n / stage_s, 1),
        "rules_scenes_per_s": round(n * args.repeat / rules_s, 1),
        "bev_scenes_per_s": round(n * args.repeat / bev_s, 1),
        "front_scenes_per_s": round(n / front_s, 1),
        "examples": examples,
    }
    print(json.dumps(result, indent=2))
    print(
        f"scenes={n} flagged={summary['flagged']} flagged_fraction={summary['flagged_fraction']} "
        f"stage_scenes_per_s={result['stage_scenes_per_s']} rules_scenes_per_s={result['rules_scenes_per_s']} "
        f"bev_scenes_per_s={result['bev_scenes_per_s']}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
