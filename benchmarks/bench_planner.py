"""Planner benchmark: train on the bundled sample (bounded time), Behavioral Diagnostics on held-out logs.

1. ``ingest`` the bundled sample (data/sample) and ``train-planner`` (defaults, ``--max-minutes`` bound)
   into ``runs/<run>/``; the held-out logs are the training stage's validation logs.
2. For every held-out scene (0.5 s windows), k = 32 samples with the scene's own command at each noise
   scale: Quality (minADE / minFDE to the GT), Diversity (mean pairwise ADE / FDE), and the share of
   samples with PDMS > 0.95 (fte_pipeline.scoring.api.score_trajectories, when importable).
3. Command switching: mean final pose of the samples for each of the four intents (noise scale 1.0).
4. Throughput: sampled trajectories per second (features + noise + 5 DDIM steps) for batches of 32
   scenes x 32 samples on ``--device``.
5. Pictures in runs/<run>/bench/: diversity against noise scale, BEV of the 32 samples for a few scenes,
   and one scene's samples for all four intents.

Last line: ``samples_per_s=<float> minFDE32=<float> pFDE32=<float>`` (noise scale 1.0).

    .venv/bin/python benchmarks/bench_planner.py [--device cuda] [--max-minutes 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fte_pipeline.planner.interface import DiffusionPlanner, sample_seeds  # noqa: E402
from fte_pipeline.rl.diagnostics import behavioral_diagnostics  # noqa: E402
from fte_pipeline.runner.executor import run_stage  # noqa: E402
from fte_pipeline.scene.datatypes import COMMANDS, Scene  # noqa: E402
from fte_pipeline.scene.io import read_scenes  # noqa: E402


def _pdms(scene: Scene, samples: np.ndarray) -> np.ndarray | None:
    """(k,) PDMS of the samples, or None when the scorer is missing or the scene cannot be scored."""
    try:
        from fte_pipeline.scoring.api import score_trajectories
    except ImportError:
        return None
    try:
        return score_trajectories(scene, samples)["pdms"].to_numpy(dtype=np.float64)
    except ValueError as exc:  # ScoringInputError (no drivable area / route) is a ValueError
        print(f"  (not scored: {exc})")
        return None


def _throughput(planner: DiffusionPlanner, scenes: list[Scene], k: int, repeats: int) -> float:
    batch = (scenes * (32 // len(scenes) + 1))[:32]
    intents = [s.ego.command_name for s in batch]
    seeds = np.arange(len(batch) * k, dtype=np.int64).reshape(len(batch), k)
    planner.sample(batch, intents, k, 1.0, seeds)  # warm-up
    if planner.device.startswith("cuda"):
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(repeats):
        planner.sample(batch, intents, k, 1.0, seeds)
    return repeats * len(batch) * k / (time.perf_counter() - start)


def _plots(out: Path, scales: list[float], rows: list[dict], bev: list[tuple[Scene, np.ndarray]], intents: tuple[Scene, dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fte_pipeline.visualization.bev import plot_scene

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for key, label in (("mean_pade", "mean pairwise ADE"), ("mean_pfde", "mean pairwise FDE"), ("min_ade", "minADE"), ("min_fde", "minFDE")):
        ax.plot(scales, [r[key] for r in rows], "o-" if key.startswith("mean") else "s--", label=label)
    ax.set_xlabel("noise scale")
    ax.set_ylabel("metres (k = 32)")
    ax.set_title("planner diversity / quality vs noise scale (held-out logs)", fontsize=8)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "diversity_vs_noise_scale.png", dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(1, len(bev), figsize=(4 * len(bev), 4.2))
    for ax, (scene, samples) in zip(np.atleast_1d(axes), bev):
        plot_scene(scene, samples, ax=ax, title=f"{scene.token} [{scene.ego.command_name}] k={len(samples)} s=1.0")
    fig.tight_layout()
    fig.savefig(out / "bev_samples.png", dpi=90)
    plt.close(fig)
    scene, per_intent = intents
    colors = {"left": "#1f77b4", "straight": "#2ca02c", "right": "#9467bd", "unknown": "#7f7f7f"}
    fig, ax = plt.subplots(figsize=(5, 5))
    traj = np.concatenate(list(per_intent.values()))
    cols = [colors[i] for i, v in per_intent.items() for _ in range(len(v))]
    plot_scene(scene, traj, ax=ax, colors=cols, title=f"{scene.token}: intents left/straight/right/unknown = blue/green/purple/grey")
    fig.tight_layout()
    fig.savefig(out / "bev_intents.png", dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="bench_planner", help="run name under runs/")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--max-minutes", type=float, default=3.0, help="training wall-clock bound")
    ap.add_argument("--epochs", type=int, default=None, help="override the train-planner epochs")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    ap.add_argument("--precision", default="fp32", choices=("fp32", "bf16"), help="sampling precision of the planner")
    ap.add_argument("--k", type=int, default=32)
    ap.add_argument("--noise-scales", type=float, nargs="+", default=[1.0, 1.5, 2.0])
    ap.add_argument("--no-pdms", action="store_true", help="skip PDM scoring")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="extra train-planner options, e.g. d_model=96")
    args = ap.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    run = REPO / "runs" / args.run
    ingest = run_stage("ingest", run, show_progress=False)
    train_opts = {"max_minutes": args.max_minutes, "threads": args.threads}
    if args.epochs:
        train_opts["epochs"] = args.epochs
    train_opts.update(item.split("=", 1) for item in args.set)
    start = time.perf_counter()
    trained = run_stage("train-planner", run, train_opts, device=args.device, show_progress=False)
    train_s = time.perf_counter() - start
    if trained["status"] != "complete":
        print(json.dumps(trained["shards"], indent=2, default=str))
        return 1
    summary = json.loads((run / "train-planner" / "training.json").read_text())
    planner = DiffusionPlanner.load(str(run / "train-planner" / "planner.pt"), args.device, precision=args.precision)
    held_out = set(summary["val_logs"])
    shards = [run / "ingest" / name for name in sorted(ingest["shards"])]
    scenes = [s for p in shards for s in read_scenes(p) if s.log_id in held_out]
    print(f"trained {summary['epochs_run']} epochs ({summary['stopped_by']}) on {summary['num_train_examples']} examples in "
          f"{train_s:.0f} s; final train/val eps-MSE {summary['train_loss'][-1]:.4f}/{summary['val_loss'][-1]:.4f}; "
          f"held-out logs {sorted(held_out)}: {len(scenes)} scenes")
    gt = np.stack([s.ego.future_poses for s in scenes])
    rows = []
    for scale in args.noise_scales:
        samples = np.concatenate([
            planner.sample(scenes[i : i + 32], [s.ego.command_name for s in scenes[i : i + 32]], args.k, scale,
                           np.stack([sample_seeds(0, s.token, s.ego.command_name, scale, args.k) for s in scenes[i : i + 32]]))
            for i in range(0, len(scenes), 32)
        ])
        pdms = None if args.no_pdms else [_pdms(s, x) for s, x in zip(scenes, samples)]
        scored = [p for p in (pdms or []) if p is not None]
        row = behavioral_diagnostics(samples, gt, k=args.k)
        row["noise_scale"] = scale
        row["share_pdms_gt_0.95"] = float(np.mean(np.concatenate(scored) > 0.95)) if scored else float("nan")
        row["mean_pdms"] = float(np.mean(np.concatenate(scored))) if scored else float("nan")
        row["scored_scenes"] = len(scored)
        rows.append(row)
        if scale == args.noise_scales[0]:
            first = samples
    print(f"{'scale':>6} {'minADE':>7} {'minFDE':>7} {'pADE':>7} {'pFDE':>7} {'PDMS>0.95':>10} {'meanPDMS':>9} (k={args.k}, {len(scenes)} scenes)")
    for r in rows:
        print(f"{r['noise_scale']:>6.2f} {r['min_ade']:>7.3f} {r['min_fde']:>7.3f} {r['mean_pade']:>7.3f} {r['mean_pfde']:>7.3f} "
              f"{r['share_pdms_gt_0.95']:>10.3f} {r['mean_pdms']:>9.3f}  ({r['scored_scenes']} scored)")
    for intent in COMMANDS:  # command switching: where the samples end for each intent, over all held-out scenes
        ends = np.concatenate([
            planner.sample(scenes[i : i + 32], [intent] * len(scenes[i : i + 32]), args.k, 1.0,
                           np.stack([sample_seeds(0, s.token, intent, 1.0, args.k) for s in scenes[i : i + 32]]))[:, :, -1]
            for i in range(0, len(scenes), 32)
        ])
        print(f"intent {intent:>8}: final x {ends[..., 0].mean():6.2f} m, y {ends[..., 1].mean():6.2f} m, heading {ends[..., 2].mean():6.3f} rad (mean)")
    speed = _throughput(planner, scenes, args.k, repeats=3)
    out = run / "bench"
    out.mkdir(parents=True, exist_ok=True)
    picks = np.linspace(0, len(scenes) - 1, min(3, len(scenes))).astype(int)
    turn = next((s for s in scenes if s.ego.command_name != "straight"), scenes[0])
    per_intent = {i: planner.sample([turn], [i], 16, 1.0, sample_seeds(0, turn.token, i, 1.0, 16)[None])[0] for i in COMMANDS}
    _plots(out, args.noise_scales, rows, [(scenes[i], first[i]) for i in picks], (turn, per_intent))
    (out / "results.json").write_text(json.dumps({"rows": rows, "samples_per_s": speed, "device": args.device, "precision": args.precision,
                                                  "threads": torch.get_num_threads(), "train": {k: summary[k] for k in
                                                  ("epochs_run", "stopped_by", "num_train_examples", "seconds")}}, indent=2) + "\n")
    ref = next((r for r in rows if r["noise_scale"] == 1.0), rows[0])
    print(f"pictures and results.json in {out}")
    print(f"samples_per_s={speed:.1f} minFDE32={ref['min_fde']:.3f} pFDE32={ref['mean_pfde']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
