"""Every score column of every scene, for bit-identity checks of scorer speed changes.

``python benchmarks/score_arrays.py dump OUT.npz [--run NAME | --scenes PATH ...]`` scores each scene's
``bench_scorer`` candidates (64, deterministic per token) cold at K = 64, then warm at K = 64 / 8 / 1, and
saves every ``score_columns`` column as ``<token>/<cold|64|8|1>/<column>``;
``python benchmarks/score_arrays.py compare A.npz B.npz`` exits 1 unless both hold the same arrays with the
same bytes (run ``dump`` once per code version, e.g. from a ``git archive`` copy with its PYTHONPATH).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"  # BLAS sums differently with other thread counts (see docs/scoring.md)

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_scorer import perturbed_candidates, scene_shard_paths  # noqa: E402

SHAPES = (64, 8, 1)


def dump(args) -> int:
    from fte_pipeline.scene.io import read_scenes
    from fte_pipeline.scoring.api import SCORE_COLUMNS, ScorerConfig, ScoringInputError, score_columns

    config, out, skipped = ScorerConfig(), {}, 0
    for path in scene_shard_paths(args, "score_arrays"):
        for scene in read_scenes(path):
            cands = perturbed_candidates(scene, max(SHAPES), 0)
            try:
                tables = {"cold": score_columns(scene, cands, config=config)}
            except ScoringInputError:
                skipped += 1
                continue
            tables.update({str(k): score_columns(scene, cands[:k], config=config) for k in SHAPES})
            for shape, table in tables.items():
                for column in SCORE_COLUMNS:
                    out[f"{scene.token}/{shape}/{column}"] = table[column]
    np.savez(args.out, **out)
    print(f"score_arrays: {len(out)} arrays of {len(out) // (len(SCORE_COLUMNS) * (len(SHAPES) + 1))} scenes "
          f"({skipped} unscorable skipped) -> {args.out}")
    return 0


def compare(args) -> int:
    a, b = np.load(args.a), np.load(args.b)
    if set(a.files) != set(b.files):
        print(f"score_arrays: different arrays: {len(set(a.files) ^ set(b.files))} names in only one file")
        return 1
    differ = [k for k in a.files if a[k].dtype != b[k].dtype or a[k].tobytes() != b[k].tobytes()]
    print(f"score_arrays: {len(a.files)} arrays compared, {len(differ)} differ" + (f", e.g. {differ[:5]}" if differ else ""))
    return 1 if differ else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("dump", help="score every scene and save the columns")
    d.add_argument("out")
    d.add_argument("--run", help="read scenes from <runs-root>/<run>/ingest (default: ingest the bundled sample)")
    d.add_argument("--runs-root", default="runs")
    d.add_argument("--scenes", nargs="+", help="scene shard files")
    c = sub.add_parser("compare", help="exit 1 unless two dumps are byte-identical")
    c.add_argument("a")
    c.add_argument("b")
    args = parser.parse_args(argv)
    return dump(args) if args.command == "dump" else compare(args)


if __name__ == "__main__":
    raise SystemExit(main())
