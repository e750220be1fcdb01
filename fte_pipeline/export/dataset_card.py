"""The dataset card (``README.md`` beside the exported folders): sources, licenses, counts, stats, how to train.

It carries Hugging Face ``configs`` front matter so ``load_dataset(<export dir>, "sft" | "rl" | "verl")`` works,
and sits outside the shard folders, which hold Parquet only (LLaMA-Factory and EasyR1 list those folders).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fte_pipeline.scene.trajectory_text import TrajectoryStats

CODE_LICENSE = "Apache-2.0"


@dataclass
class CardFacts:
    """Everything the card states.

    Attributes:
        run: run name.
        sources: per source dataset: {"scenes": int, "license": licence name, "hub_id": Hugging Face licence id,
            "terms": terms-of-use URL, "commercial": bool} (``sources.licenses.DatasetLicense`` fields).
        stage_counts: per pipeline stage (pipeline order): {"status", "rows", "skipped_items"} from its manifest.
        drop_reasons: select-stage counts per drop reason ("kept" for kept rows), {} if unknown.
        sft_rows: {"human": int, "expansion": int}.
        rl_rows: {"train": int, "test": int}.
        views: {"camera": int, "bev": int} scenes by exported image kind; row_views: the same for SFT records.
        image_policy: the export's image policy; policy_skips: scenes it skipped (no camera under "camera").
        stats: the exported normalization statistics; stats_provenance: ``stats_provenance.json`` (fingerprint,
            source, origin, num_points, ...).
        rescore: answer re-score counts (metric, min, checked_human, checked_expansions, human_at_or_below,
            dropped), {} if unknown.
        verl: whether the verl variant was written.
        verl_files: the verl shard file names per split ({"train": [...], "test": [...]}).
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
    row_views: dict[str, int] = field(default_factory=dict)
    image_policy: str = "auto"
    policy_skips: int = 0
    stats_provenance: dict[str, Any] = field(default_factory=dict)
    rescore: dict[str, Any] = field(default_factory=dict)
    verl_files: dict[str, list[str]] = field(default_factory=dict)
    verl: bool = False
    dataset_name: str = "fte_sft"
    failures: int = 0


def card_license(sources: dict[str, dict[str, Any]]) -> str:
    """The card's ``license`` id: the one every source shares, else ``other`` (the body lists them)."""
    ids = {v["hub_id"] for v in sources.values()}
    return ids.pop() if len(ids) == 1 else "other"


def _front_matter(facts: CardFacts) -> str:
    lines = [
        "---",
        f"license: {card_license(facts.sources)}",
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
    prov = facts.stats_provenance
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
        "Each source dataset keeps its own data licence and terms of use, listed below; using this export binds "
        "you to every one of them" + ("" if all(v.get("commercial") for v in facts.sources.values()) else
                                       " (not all permit commercial use)") + f". Pipeline code: {CODE_LICENSE}.",
        "",
        _table(
            ["source", "scenes", "license", "terms of use"],
            [[name, v["scenes"], v["license"], v["terms"]] for name, v in sorted(facts.sources.items())],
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
        *_images_section(facts),
        *_rescore_section(facts),
        "## Trajectory normalization",
        "",
        f"`future_trajectory` strings hold per-step z-scores `z = (v - mean[t]) / std[t]`; de-normalize with "
        f"`v = z * std + mean` using **this export's `stats.json`** and no other file: {prov.get('origin', 'unknown origin')}, "
        f"num_points = {s.num_points}, fingerprint `{prov.get('fingerprint', s.fingerprint())}` "
        "(recorded in `stats_provenance.json` and in every RL row's `answer.stats_fingerprint`; the shipped "
        "`reward.py` refuses statistics with another fingerprint).",
        "",
        *(
            [
                f"**Warning**: these statistics come from only {s.num_points} trajectories (fewer than the stats "
                f"stage's min_points = {prov.get('min_points')}); they differ from the released navtrain statistics, "
                "so released scripts left pointing at `stats/trajectory_stats_train.json` decode these answers metres "
                "off. To fine-tune released checkpoints, export with `fte stats --source navtrain`.",
                "",
            ]
            if prov.get("below_min_points")
            else []
        ),
        _table(
            ["step (s)", "mean x", "mean y", "mean heading", "std x", "std y", "std heading"],
            [[f"{0.5 * (t + 1):.1f}"] + [f"{v:.6g}" for v in list(s.mean[t]) + list(s.std[t])] for t in range(len(s.mean))],
        ),
        "",
        "## Layout",
        "",
        "```",
        "README.md              this card (HF configs: sft, rl" + (", verl" if facts.verl else "") + ")",
        f"dataset_info.json      LLaMA-Factory entry `{facts.dataset_name}` (file_name: sft)",
        "stats.json             normalization statistics {mean, std, num_points} the answers were written with",
        "stats_provenance.json  their fingerprint, source, origin and point count",
        "reward.py              verl (compute_score) and EasyR1 (compute_score_easyr1) reward functions bound to stats.json",
        "rescore.json           answers re-scored as the reward reads them; every dropped expansion",
        "sft/train-*.parquet    sharegpt records: id, candidate_id, kind, images, view, system, conversations",
        "rl/data/train-*.parquet, rl/data/test-*.parquet   EasyR1: images, problem, answer{token, gt, stats_fingerprint}, view",
    ]
    if facts.verl:
        parts.append("rl/verl/train-*.parquet, rl/verl/test-*.parquet   verl: data_source, prompt, images, ability, reward_model, extra_info")
    parts += ["```", "", *recipes(facts)]
    return "\n".join(parts)


def _images_section(facts: CardFacts) -> list[str]:
    rows, scenes = facts.row_views, facts.views
    return [
        "## Images",
        "",
        f"Image policy `{facts.image_policy}` (`camera`: front camera only; `bev`: the BEV raster everywhere; `any`: "
        "camera, else BEV; `auto`: camera for logs recorded with a front camera, any for the others). The prompt is "
        "the released one and always says \"front view\"; the `view` column of every row says what the image is. "
        "BEV images are the filter stage's bird's-eye-view PNG (map, lane marks, traffic lights and objects at t0; "
        "no future).",
        "",
        _table(
            ["view", "scenes", "SFT records"],
            [["camera", scenes.get("camera", 0), rows.get("camera", 0)], ["bev", scenes.get("bev", 0), rows.get("bev", 0)]],
        ),
        "",
        f"Scenes skipped because the policy requires a camera they lack: {facts.policy_skips}.",
        "",
    ]


def _rescore_section(facts: CardFacts) -> list[str]:
    r = facts.rescore
    if not r or r.get("metric") == "none":
        return ["## Answer re-score", "", "Off (`rescore_metric: none`): answers were not re-scored.", ""]
    return [
        "## Answer re-score",
        "",
        f"Every answer's `future_trajectory` was parsed as the RL reward parses it (2 decimals), de-normalized with "
        f"`stats.json` and scored with `{r['metric']}`; an expansion is kept only if that score is > {r['min']}.",
        "",
        _table(
            ["answers", "count"],
            [
                ["expansions checked", r.get("checked_expansions", 0)],
                [f"expansions dropped (score <= {r['min']}; listed in rescore.json)", r.get("dropped", 0)],
                ["human GT answers checked (always kept)", r.get("checked_human", 0)],
                [f"human GT answers scoring <= {r['min']}", r.get("human_at_or_below", 0)],
            ],
        ),
        "",
    ]


#: The released reward's parser (``NAVSIM_TRAJ_PARSER_FUNC``); without it the released reward raises ValueError.
RELEASED_PARSER = "verl.utils.reward_score.navsim.helper:parse_trajectory_string_after_tag"
#: The released reward function, relative to the Curious-VLA ``EasyR1/`` folder.
RELEASED_REWARD = "./verl/utils/reward_score/navsim/navsim_reward_text.py:compute_score_fast"


def recipes(facts: CardFacts) -> list[str]:
    """The "How to train" section: commands that run as written (``<this folder>`` is the export folder)."""
    out = [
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
        "**GRPO with EasyR1** (the Curious-VLA fork or upstream EasyR1). Give the data as `<this folder>/rl/data@train`: "
        "both load that folder (upstream reads the file type from its listing, which holds only Parquet shards); the "
        "released scripts' spelling, the folder above `data/` (`<this folder>/rl@train`), loads in the fork only. "
        "The released reward needs `NAVSIM_STAT_PATH` pointing at **this** `stats.json` and `NAVSIM_TRAJ_PARSER_FUNC` "
        "(without it, it raises `ValueError: NAVSIM_TRAJ_PARSER_FUNC is required`). Start a scoring server for the "
        "run's scenes first (`fte serve-scorer --run <run>`, port 8901, the released API).",
        "",
        "```bash",
        "export NAVSIM_STAT_PATH=<this folder>/stats.json",
        f"export NAVSIM_TRAJ_PARSER_FUNC={RELEASED_PARSER}",
        "python3 -m verl.trainer.main config=examples/config_vla.yaml \\",
        "  data.train_files=<this folder>/rl/data@train data.val_files=<this folder>/rl/data@test \\",
        "  data.prompt_key=problem data.answer_key=answer data.image_key=images data.format_prompt=null \\",
        f"  worker.reward.reward_function={RELEASED_REWARD}",
        "```",
        "",
        "or, with this export's own reward (checks the stats fingerprint; needs `fte_pipeline` installed; scores through "
        "the server at `FTE_SCORER_URL`, default `http://127.0.0.1:8901`, or in-process from `FTE_SCENES=<run>/ingest`):",
        "`worker.reward.reward_function=<this folder>/reward.py:compute_score_easyr1`.",
        "",
    ]
    if facts.verl:
        def files(split: str) -> str:
            return "[" + ",".join(f"<this folder>/rl/verl/{n}" for n in facts.verl_files.get(split, [])) + "]"

        out += [
            "**GRPO with verl** (explicit file lists; `data_source` selects the reward, `reward.py` computes it):",
            "",
            "```bash",
            f"python3 -m verl.trainer.main_ppo data.train_files=\"{files('train')}\" \\",
            f"  data.val_files=\"{files('test')}\" data.image_key=images \\",
            "  custom_reward_function.path=<this folder>/reward.py custom_reward_function.name=compute_score",
            "```",
            "",
        ]
    out += [
        "**Loading with datasets**: `datasets.load_dataset(\"parquet\", data_dir=\"<this folder>/rl/data\")` or "
        "`load_dataset(\"<this folder>\", \"sft\")`; images decode to PIL.",
        "",
    ]
    return out
