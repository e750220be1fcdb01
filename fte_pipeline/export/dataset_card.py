"""The dataset card (``README.md`` beside the exported folders): sources, licenses, counts, stats, how to train.

It carries Hugging Face ``configs`` front matter so ``load_dataset(<export dir>, "sft" | "rl" | "verl")`` works,
and sits outside the shard folders, which hold Parquet only (LLaMA-Factory and EasyR1 list those folders).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fte_pipeline.export.trajectory_text import TrajectoryStats

DATA_LICENSE = "CC BY-NC-SA 4.0"
CODE_LICENSE = "Apache-2.0"


@dataclass
class CardFacts:
    """Everything the card states.

    Attributes:
        run: run name.
        sources: per source dataset: {"scenes": int, "licenses": sorted list of license strings}.
        stage_counts: per pipeline stage (pipeline order): {"status", "rows", "skipped_items"} from its manifest.
        drop_reasons: select-stage counts per drop reason ("kept" for kept rows), {} if unknown.
        sft_rows: {"human": int, "expansion": int}.
        rl_rows: {"train": int, "test": int}.
        views: {"camera": int, "bev": int} scenes by exported image kind.
        stats: the exported normalization statistics; stats_config: the stats stage options.
        verl: whether the verl variant was written.
        dataset_name: the LLaMA-Factory dataset name in dataset_info.json.
        failures: number of samples skipped by the export, with reasons in its manifest.
    """

    run: str
    sources: dict[str, dict[str, Any]]
    stage_counts: dict[str, dict[str, Any]]
    drop_reasons: dict[str, int]
    sft_rows: dict[str, int]
    rl_rows: dict[str, int]
    views: dict[str, int]
    stats: TrajectoryStats
    stats_config: dict[str, Any] = field(default_factory=dict)
    verl: bool = False
    dataset_name: str = "fte_sft"
    failures: int = 0


def _front_matter(facts: CardFacts) -> str:
    lines = [
        "---",
        "license: cc-by-nc-sa-4.0",
        f"pretty_name: FTE driving VLA data ({facts.run})",
        "task_categories:",
        "- image-text-to-text",
        "configs:",
        "- config_name: sft",
        "  data_files:",
        "  - split: train",
        "    path: sft/train-*.parquet",
        "- config_name: rl",
        "  default: true",
        "  data_files:",
        "  - split: train",
        "    path: rl/data/train-*.parquet",
        "  - split: test",
        "    path: rl/data/test-*.parquet",
    ]
    if facts.verl:
        lines += [
            "- config_name: verl",
            "  data_files:",
            "  - split: train",
            "    path: rl/verl/train-*.parquet",
            "  - split: test",
            "    path: rl/verl/test-*.parquet",
        ]
    return "\n".join(lines + ["---", ""])


def _table(header: list[str], rows: list[list[Any]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def render_card(facts: CardFacts) -> str:
    """The README.md text (deterministic for identical facts)."""
    s = facts.stats
    stats_origin = (
        "the released Curious-VLA navtrain statistics (compatible with released checkpoints)"
        if facts.stats_config.get("source") == "navtrain"
        else f"statistics computed by this run's `stats` stage over its {facts.stats_config.get('trajectories', 'gt')} trajectories"
    )
    parts = [
        _front_matter(facts),
        f"# FTE driving dataset: run `{facts.run}`",
        "",
        "Feasible Trajectory Expansion (FTE) data for driving vision-language-action models, in the released "
        "Curious-VLA formats: LLaMA-Factory SFT records and EasyR1 GRPO rows"
        + (" (plus a verl variant)" if facts.verl else "")
        + ". Every file and column is described in `docs/formats.md` of the fte_pipeline repository.",
        "",
        "## Sources and licenses",
        "",
        f"Data license: **{DATA_LICENSE}** (non-commercial, share-alike; the licenses of the source datasets "
        f"below also apply). Pipeline code: {CODE_LICENSE}.",
        "",
        _table(
            ["source", "scenes", "license"],
            [[name, v["scenes"], ", ".join(v["licenses"])] for name, v in sorted(facts.sources.items())],
        ),
        "",
        "## Counts per stage",
        "",
        _table(
            ["stage", "status", "rows", "skipped items"],
            [[name, v["status"], v["rows"], v["skipped_items"]] for name, v in facts.stage_counts.items()],
        ),
        "",
    ]
    if facts.drop_reasons:
        parts += [
            "Selection outcome per scored row (`select` stage `drop_reason`):",
            "",
            _table(["outcome", "rows"], [[k, v] for k, v in facts.drop_reasons.items()]),
            "",
        ]
    parts += [
        "## This export",
        "",
        _table(
            ["file set", "rows"],
            [
                ["SFT records, human GT", facts.sft_rows.get("human", 0)],
                ["SFT records, FTE expansions", facts.sft_rows.get("expansion", 0)],
                ["RL train (one per scene token)", facts.rl_rows.get("train", 0)],
                ["RL test (one per scene token)", facts.rl_rows.get("test", 0)],
            ],
        ),
        "",
        f"Samples skipped by the export (reasons in `export/_manifest.json`): {facts.failures}.",
        "",
        f"Images: scenes with a front camera JPEG: {facts.views.get('camera', 0)}; scenes without a camera image, "
        f"which use the filter stage's bird's-eye-view PNG instead (map, lane marks, traffic lights and objects at "
        "t0; no future), although "
        f"the prompt still says \"front view\": {facts.views.get('bev', 0)}.",
        "",
        "## Trajectory normalization",
        "",
        f"`future_trajectory` strings hold per-step z-scores `z = (v - mean[t]) / std[t]` with {stats_origin}; "
        f"`stats.json` (num_points = {s.num_points}) is beside this card. De-normalize with `v = z * std + mean`.",
        "",
        _table(
            ["step (s)", "mean x", "mean y", "mean heading", "std x", "std y", "std heading"],
            [[f"{0.5 * (t + 1):.1f}"] + [f"{v:.6g}" for v in list(s.mean[t]) + list(s.std[t])] for t in range(len(s.mean))],
        ),
        "",
        "## Layout",
        "",
        "```",
        "README.md            this card (HF configs: sft, rl" + (", verl" if facts.verl else "") + ")",
        f"dataset_info.json    LLaMA-Factory entry `{facts.dataset_name}` (file_name: sft)",
        "stats.json           normalization statistics {mean, std, num_points}",
        "sft/train-*.parquet  sharegpt records: id, candidate_id, kind, images, system, conversations",
        "rl/data/train-*.parquet, rl/data/test-*.parquet   EasyR1: images, problem, answer{token, gt}",
    ]
    if facts.verl:
        parts.append("rl/verl/train-*.parquet, rl/verl/test-*.parquet   verl: data_source, prompt, images, ability, reward_model, extra_info")
    parts += [
        "```",
        "",
        "## How to train",
        "",
        "**SFT with LLaMA-Factory** (Qwen2.5-VL, the released two-stage recipe): in the training YAML set",
        "",
        "```yaml",
        "dataset_dir: <this folder>",
        f"dataset: {facts.dataset_name}",
        "template: qwen2_vl",
        "image_max_pixels: 262144",
        "```",
        "",
        "then `llamafactory-cli train sft_stage1.yaml` and `sft_stage2.yaml`. Images are embedded, so no media_dir is needed.",
        "",
        "**GRPO with EasyR1** (point it at the folder holding only the shards):",
        "",
        "```bash",
        "python3 -m verl.trainer.main config=examples/config_vla.yaml \\",
        "  data.train_files=<this folder>/rl/data@train data.val_files=<this folder>/rl/data@test \\",
        "  data.prompt_key=problem data.answer_key=answer data.image_key=images data.format_prompt=null",
        "```",
        "",
        "The reward parses `future_trajectory`, de-normalizes it with `stats.json` (set `NAVSIM_STAT_PATH`) and scores "
        "it with the PDM scoring server (`fte serve-scorer`) by `answer.token`.",
        "",
    ]
    if facts.verl:
        parts += [
            "**GRPO with verl** (explicit file lists):",
            "",
            "```bash",
            "python3 -m verl.trainer.main_ppo data.train_files=\"[<this folder>/rl/verl/train-00000-of-0000N.parquet,...]\" \\",
            "  data.val_files=\"[<this folder>/rl/verl/test-00000-of-00001.parquet]\" data.image_key=images \\",
            "  custom_reward_function.path=<reward.py> custom_reward_function.name=compute_score",
            "```",
            "",
        ]
    parts += [
        "**Loading with datasets**: `datasets.load_dataset(\"parquet\", data_dir=\"<this folder>/rl/data\")` or "
        "`load_dataset(\"<this folder>\", \"sft\")`; images decode to PIL.",
        "",
    ]
    return "\n".join(parts)
