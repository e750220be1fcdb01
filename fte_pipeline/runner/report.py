"""``fte report``: the summary table and plots of one run, from its manifests and shards.

Writes ``runs/<run>/report/report.md`` (+ ``summary.json`` and PNG plots) and prints the table:
scenes, challenging scenes, candidates, passing safety, after diversity, expansions per scene,
SFT rows, RL rows. A run on an object store (``--runs-root s3://bucket/runs``) is read through this
node's scratch copy (manifests and the shards of :data:`READ_STAGES`, :func:`remote.pull_run`) and its
report is uploaded to ``<run>/report/`` in the store.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from fte_pipeline.runner import remote
from fte_pipeline.runner.atomic import atomic_write_json, atomic_write_text
from fte_pipeline.runner.manifest import load_manifest
from fte_pipeline.runner.registry import STAGES
from fte_pipeline.runner.storage import ObjectStore, is_uri, join_uri

#: the stages whose outputs the report reads (every stage's manifest is read too).
READ_STAGES = ("ingest", "filter", "expand", "score", "select", "export")


def _shards(stage_dir: Path, prefix: str) -> list[Path]:
    return sorted(stage_dir.glob(f"{prefix}-*.parquet"))


def _read_columns(paths: list[Path], columns: list[str]) -> pd.DataFrame:
    frames = []
    for p in paths:
        available = pq.ParquetFile(p).schema_arrow.names
        frames.append(pq.read_table(p, columns=[c for c in columns if c in available]).to_pandas())
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=columns)


def _count_parquet_rows(folder: Path) -> int:
    return sum(pq.ParquetFile(p).metadata.num_rows for p in folder.rglob("*.parquet")) if folder.is_dir() else 0


def collect_summary(run_dir: Path) -> dict[str, Any]:
    """Counts per stage for the run in ``run_dir`` (stages that did not run are left out)."""
    summary: dict[str, Any] = {"run": run_dir.name, "stages": {}}
    for stage in STAGES:
        manifest = load_manifest(run_dir / stage)
        if manifest is not None:
            summary["stages"][stage] = {
                "status": manifest.get("status"),
                "rows": manifest.get("num_rows"),
                "skipped_items": manifest.get("num_failures"),
                "seconds": manifest.get("seconds"),
            }
    table: dict[str, Any] = {}
    scenes = _read_columns(_shards(run_dir / "ingest", "scenes"), ["token", "source"])
    if len(scenes):
        table["scenes"] = len(scenes)
        summary["scenes_per_source"] = scenes["source"].value_counts().sort_index().to_dict()
    flt = _read_columns(_shards(run_dir / "filter", "filter"), ["token", "challenging"])
    if len(flt):
        table["challenging scenes"] = int(flt["challenging"].sum())
        table["challenging fraction"] = round(float(flt["challenging"].mean()), 4)
    cands = _read_columns(_shards(run_dir / "expand", "candidates"), ["token", "kind"])
    if len(cands):
        table["candidates"] = len(cands)
    sel = _read_columns(_shards(run_dir / "select", "selected"), ["token", "kind", "selected", "drop_reason", "pdms"])
    if len(sel):
        expansions = sel[sel["kind"] != "human"]
        safe = ~expansions["drop_reason"].isin(["unsafe_pdms", "below_human", "invalid"])
        table["passing safety"] = int(safe.sum())
        table["after diversity"] = int(expansions["selected"].sum())
        per_scene = expansions[expansions["selected"]].groupby("token").size()
        n_scenes = max(int(sel["token"].nunique()), 1)
        table["expansions per scene"] = round(float(per_scene.sum() / n_scenes), 3)
        reasons = expansions["drop_reason"].str.split(":").str[0].replace("", "kept")
        summary["drop_reasons"] = reasons.value_counts().to_dict()
    export_dir = run_dir / "export"
    if export_dir.is_dir():
        table["SFT rows"] = _count_parquet_rows(export_dir / "sft")
        table["RL rows"] = _count_parquet_rows(export_dir / "rl")
    summary["table"] = table
    return summary


def _plots(run_dir: Path, out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    scores = _read_columns(_shards(run_dir / "score", "scores"), ["token", "kind", "pdms", "epdms", "noise_scale"])
    if len(scores):
        fig, ax = plt.subplots(figsize=(6, 3.5))
        bins = np.linspace(0, 1, 41)
        for kind, group in scores.groupby("kind"):
            ax.hist(group["pdms"].dropna(), bins=bins, alpha=0.6, label=f"{kind} (n={len(group)})", density=True)
        ax.axvline(0.95, color="k", ls="--", lw=1, label="safety threshold 0.95")
        ax.set_xlabel("PDMS (v1.1)")
        ax.set_ylabel("density")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out_dir / "pdms_hist.png", dpi=100)
        plt.close(fig)
        written.append("pdms_hist.png")
    sel = _read_columns(_shards(run_dir / "select", "selected"), ["token", "kind", "selected"])
    if len(sel):
        per_scene = sel[(sel["kind"] != "human") & sel["selected"]].groupby("token").size()
        per_scene = per_scene.reindex(sel["token"].unique(), fill_value=0)
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.hist(per_scene.values, bins=np.arange(per_scene.max() + 2) - 0.5, color="#2ca02c")
        ax.set_xlabel("selected expansions per scene")
        ax.set_ylabel("scenes")
        fig.tight_layout()
        fig.savefig(out_dir / "expansions_per_scene.png", dpi=100)
        plt.close(fig)
        written.append("expansions_per_scene.png")
    written += _bev_examples(run_dir, out_dir)
    return written


def _bev_examples(run_dir: Path, out_dir: Path, count: int = 4) -> list[str]:
    """BEV pictures of the scenes with the most selected expansions (candidates in grey, kept in color)."""
    from fte_pipeline.scene.codec import arrow_to_poses
    from fte_pipeline.scene.io import read_scenes
    from fte_pipeline.visualization.bev import save_scene_png

    sel_paths = _shards(run_dir / "select", "selected")
    scene_paths = _shards(run_dir / "ingest", "scenes")
    if not sel_paths or len(sel_paths) != len(scene_paths):
        return []
    written = []
    best: list[tuple[int, int, str]] = []
    for i, p in enumerate(sel_paths):
        df = pq.read_table(p, columns=["token", "kind", "selected"]).to_pandas()
        counts = df[(df["kind"] != "human") & df["selected"]].groupby("token").size()
        best += [(int(n), i, t) for t, n in counts.items()]
    best.sort(key=lambda x: (-x[0], x[2]))
    for n, shard, token in best[:count]:
        table = pq.read_table(sel_paths[shard]).to_pandas()
        rows = table[(table["token"] == token) & (table["kind"] != "human")]
        import pyarrow as pa

        poses = arrow_to_poses(pa.array(rows["poses"].tolist(), type=pa.list_(pa.float64(), 24)))
        keep = rows["selected"].to_numpy()
        scene = next(read_scenes(scene_paths[shard], [token]))
        colors = ["#8c8c8c" if not k else "#1f77b4" for k in keep]
        order = np.argsort(keep, kind="stable")  # draw kept ones last
        name = f"bev_{token}.png"
        save_scene_png(out_dir / name, scene, poses[order], colors=[colors[j] for j in order],
                       title=f"{scene.source} {token}: {n} kept of {len(rows)} candidates")
        written.append(name)
    return written


def write_report(run_dir: Path) -> dict[str, Any]:
    out_dir = run_dir / "report"
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = collect_summary(run_dir)
    images = _plots(run_dir, out_dir)
    lines = [f"# Run report: {run_dir.name}", "", "| quantity | value |", "| --- | --- |"]
    lines += [f"| {k} | {v} |" for k, v in summary["table"].items()]
    lines += ["", "## Stages", "", "| stage | status | rows | skipped items | seconds |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {s} | {d['status']} | {d['rows']} | {d['skipped_items']} | {d['seconds']} |" for s, d in summary["stages"].items()]
    if "scenes_per_source" in summary:
        lines += ["", "## Scenes per source", ""] + [f"- {k}: {v}" for k, v in summary["scenes_per_source"].items()]
    if "drop_reasons" in summary:
        lines += ["", "## What happened to the expansions", ""] + [f"- {k}: {v}" for k, v in summary["drop_reasons"].items()]
    lines += ["", "## Plots", ""] + [f"![{name}]({name})" for name in images]
    atomic_write_text(out_dir / "report.md", "\n".join(lines) + "\n")
    atomic_write_json(out_dir / "summary.json", summary)
    return summary


def format_table(summary: dict[str, Any]) -> str:
    rows = list(summary["table"].items())
    width = max((len(k) for k, _ in rows), default=10)
    return "\n".join([f"{'quantity':<{width}}  value", "-" * (width + 10)] + [f"{k:<{width}}  {v}" for k, v in rows])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="fte report", description=__doc__.splitlines()[0])
    parser.add_argument("--run", default="demo")
    parser.add_argument("--runs-root", default="runs", help="folder holding all runs, or an object-store URI (s3://bucket/runs)")
    args = parser.parse_args(argv)
    uri = join_uri(args.runs_root, args.run) if is_uri(args.runs_root) else ""
    if uri:
        try:
            run_dir = remote.pull_run(uri, READ_STAGES)
        except FileNotFoundError as exc:
            print(f"fte report: {exc}")
            return 2
    else:
        run_dir = Path(args.runs_root) / args.run
        if not run_dir.is_dir():
            print(f"fte report: no run folder {run_dir}")
            return 2
    summary = write_report(run_dir)
    if uri:
        store = ObjectStore(uri)
        for path in sorted(p for p in (run_dir / "report").iterdir() if p.is_file()):
            store.put(path, f"report/{path.name}")
    print(format_table(summary))
    print(f"report: {join_uri(uri, 'report', 'report.md') if uri else run_dir / 'report' / 'report.md'}")
    print(json.dumps(summary.get("scenes_per_source", {})))
    return 0
