"""The ``select`` stage: safety threshold + greedy geometric diversity over each scene's scored candidates.

Input: ``score`` shards (one row per candidate plus one ``kind="human"`` row per scene). Output
``selected-0000i-of-0000N.parquet``: every input row, in input order, with the score columns unchanged plus
``selected`` (bool) and ``drop_reason`` (string, "" when kept). Human GT rows are always kept (they are the GT
samples). Drop reasons, first failed check wins: ``invalid`` (non-finite poses or score, ``valid`` False from
the scorer, or no valid human row for the scene), ``intent_geometry`` (a candidate whose 4 s end pose does not
show its intent, :mod:`fte_pipeline.geometry.intent`: an inter-intent row must show the intent it was sampled and
scored under; an intra-intent row the scene's command or, where the logged command and the human disagree, the
maneuver the human GT's own end pose shows), ``unsafe_pdms``, ``below_human``, ``uncomfortable`` (a passing
candidate whose peak |lateral acceleration| over the 8 waypoint steps,
:func:`~fte_pipeline.geometry.kinematics.peak_lateral_acceleration`, exceeds ``max_lateral_acc``: NAVSIM's
comfort bound by default, which the score checks on the tracked 10 Hz rollout only, so a sharp turn taken at
speed can score C = 1 while its exported 2 Hz waypoints turn at 8 m/s^2), ``near_human``,
``near_selected:<candidate_id>``, ``cap``.
Greedy order within a scene: score descending, then (``tie_break: lateral_acc``, the default) the smoother of
equal-score candidates first, by RMS lateral acceleration over the 8 steps from t0
(:func:`~fte_pipeline.geometry.kinematics.rms_lateral_acceleration`), then ``candidate_id`` ascending
(``tie_break: candidate_id``: score, then ``candidate_id``). Both orders are deterministic and independent of the
row order; three quarters of the search sampler's passing samples tie at PDMS 1.0, so without the comfort key the
greedy 1 m diversity pass keeps whichever sideways-moving sample has the lowest id.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fte_pipeline.geometry.distance import DISTANCES
from fte_pipeline.geometry.intent import agrees, geometric_intent
from fte_pipeline.geometry.kinematics import peak_lateral_acceleration, rms_lateral_acceleration
from fte_pipeline.runner.stage import Failure, RunContext, ShardResult, ShardTask, Stage
from fte_pipeline.scene.codec import arrow_to_poses
from fte_pipeline.selection.diversity import greedy_diverse
from fte_pipeline.scoring.metrics.comfort import MAX_ABS_LAT_ACCEL
from fte_pipeline.selection.safety import safety_reasons

HUMAN_KIND = "human"
INTER_KIND = "inter"
INTRA_KIND = "intra"
INVALID = "invalid"
WRONG_GEOMETRY = "intent_geometry"
UNCOMFORTABLE = "uncomfortable"
SCORE_COLUMNS = ("pdms", "epdms")
REQUIRED_COLUMNS = ("token", "candidate_id", "kind", "poses")
TIE_BREAKS = ("candidate_id", "lateral_acc")


@dataclass
class SelectConfig:
    score: str = field(default="pdms", metadata={"help": "score column the safety filter uses: pdms (v1.1) or epdms (v2)"})
    min_score: float = field(default=0.95, metadata={"help": "keep a candidate only if its score is > this (0-1 scale)"})
    require_not_below_human: bool = field(
        default=True, metadata={"help": "also require score >= the human GT's score in the same scene - human_tolerance"}
    )
    human_tolerance: float = field(default=0.0, metadata={"help": "slack below the human GT's score that still passes"})
    distance: str = field(default="ade", metadata={"help": "trajectory distance for diversity: ade, fde or max (metres, xy)"})
    margin: float = field(default=1.0, metadata={"help": "metres; candidates within this distance of the GT or a kept one are pruned"})
    max_per_scene: int = field(default=0, metadata={"help": "keep at most this many candidates per scene (0 = no cap)"})
    tie_break: str = field(
        default="lateral_acc",
        metadata={
            "help": "order of equal-score candidates in the greedy pass: candidate_id (ascending), or lateral_acc (the "
            "smoother first: RMS lateral acceleration over the 8 steps, geometry/kinematics.py, then candidate_id)"
        },
    )
    max_lateral_acc: float = field(
        default=MAX_ABS_LAT_ACCEL,
        metadata={
            "help": "m/s^2; drop a passing candidate whose peak |lateral acceleration| over its 8 waypoint steps exceeds "
            "this (default NAVSIM's comfort bound, 4.89; 0 = off)"
        },
    )
    intent_geometry: bool = field(
        default=True,
        metadata={
            "help": "drop candidates whose 4 s end pose does not show their intent (geometry/intent.py); intra-intent "
            "rows may instead show the human GT's maneuver"
        },
    )

    def __post_init__(self) -> None:
        if self.score not in SCORE_COLUMNS:
            raise ValueError(f"select.score must be one of {SCORE_COLUMNS}, got {self.score!r}")
        if self.distance not in DISTANCES:
            raise ValueError(f"select.distance must be one of {DISTANCES}, got {self.distance!r}")
        if self.tie_break not in TIE_BREAKS:
            raise ValueError(f"select.tie_break must be one of {TIE_BREAKS}, got {self.tie_break!r}")
        if self.margin < 0 or self.max_per_scene < 0 or self.max_lateral_acc < 0:
            raise ValueError("select.margin, select.max_per_scene and select.max_lateral_acc must be >= 0")


def select_rows(table: pa.Table, config: SelectConfig, source: str = "") -> tuple[pa.Table, list[Failure]]:
    """Adds ``selected`` and ``drop_reason`` to a score table; returns it and the per-item failures."""
    missing = [c for c in REQUIRED_COLUMNS + (config.score,) if c not in table.column_names]
    if missing:
        raise KeyError(f"{source}: score table lacks columns {missing}")
    tokens = np.array(table.column("token").to_pylist(), dtype=object)
    ids = table.column("candidate_id").to_pylist()
    kinds = np.array(table.column("kind").to_pylist(), dtype=object)
    poses = arrow_to_poses(table.column("poses"))
    scores = table.column(config.score).to_numpy(zero_copy_only=False).astype(np.float64)
    n = table.num_rows
    failures: list[Failure] = []
    reasons = np.full(n, "", dtype=object)
    is_human = kinds == HUMAN_KIND
    finite_poses = np.isfinite(poses).all(axis=(1, 2))
    # rows the scorer flagged (``valid`` False) keep its zero scores; the score stage reported them already
    scorer_ok = np.array(table.column("valid").to_pylist(), dtype=bool) if "valid" in table.column_names else np.ones(n, bool)

    human_row: dict[str, int] = {}
    for i in np.flatnonzero(is_human):
        token = tokens[i]
        if token in human_row:
            reasons[i] = INVALID
            failures.append(Failure(source, f"duplicate human row {ids[i]!r}", scene=token, field="kind"))
        elif not (finite_poses[i] and scorer_ok[i]):
            reasons[i] = INVALID
            failures.append(Failure(source, "human GT poses are not finite or were rejected by the scorer", scene=token, field="poses"))
        else:
            human_row[token] = int(i)

    cand = ~is_human
    bad_pose = cand & ~finite_poses
    bad_score = cand & finite_poses & ~np.isfinite(scores)
    no_human = cand & np.array([t not in human_row for t in tokens], dtype=bool)
    for i in np.flatnonzero(bad_pose):
        failures.append(Failure(source, f"candidate {ids[i]!r} has non-finite poses", scene=tokens[i], field="poses"))
    for i in np.flatnonzero(bad_score):
        failures.append(Failure(source, f"candidate {ids[i]!r} has no {config.score}", scene=tokens[i], field=config.score))
    for token in sorted(set(tokens[no_human])):
        failures.append(Failure(source, "no valid human GT row for this scene's candidates", scene=token, field="kind"))
    invalid = bad_pose | bad_score | no_human | (cand & ~scorer_ok)
    reasons[invalid] = INVALID

    valid = cand & ~invalid
    human_idx = np.array([human_row.get(t, -1) for t in tokens], dtype=np.int64)
    human_scores = np.where(human_idx >= 0, scores[np.maximum(human_idx, 0)], np.nan)
    tolerance = config.human_tolerance if config.require_not_below_human else None
    reasons[valid] = safety_reasons(scores[valid], human_scores[valid], config.min_score, tolerance)
    if config.intent_geometry and "intent" in table.column_names:
        intents = np.array(table.column("intent").to_pylist(), dtype=object)
        shows_label = agrees(intents, poses[:, -1])
        human_end = poses[np.maximum(human_idx, 0), -1]
        shows_human = geometric_intent(poses[:, -1]) == geometric_intent(human_end)
        wrong = valid & (((kinds == INTER_KIND) & ~shows_label) | ((kinds == INTRA_KIND) & ~shows_label & ~shows_human))
        reasons[wrong] = WRONG_GEOMETRY

    if config.max_lateral_acc > 0:
        passing = np.flatnonzero(valid & (reasons == ""))
        reasons[passing[peak_lateral_acceleration(poses[passing]) > config.max_lateral_acc]] = UNCOMFORTABLE
    safe = np.flatnonzero(valid & (reasons == ""))
    # greedy order per scene: score descending, then (tie_break lateral_acc) RMS lateral acceleration ascending,
    # then candidate_id ascending
    id_arr = np.array(ids, dtype=object)
    keys = [id_arr[safe].astype(str)]
    if config.tie_break == "lateral_acc":
        keys.append(rms_lateral_acceleration(poses[safe]))
    order = safe[np.lexsort((*keys, -scores[safe], tokens[safe].astype(str)))]
    scene_of = tokens[order]
    bounds = np.flatnonzero(np.r_[True, scene_of[1:] != scene_of[:-1], True]) if len(order) else np.zeros(1, int)
    for start, stop in zip(bounds[:-1], bounds[1:]):
        rows = order[start:stop]
        human = poses[human_row[scene_of[start]]]
        reasons[rows] = greedy_diverse(
            poses[rows], [ids[i] for i in rows], human, config.margin, config.distance, config.max_per_scene
        )

    out = table.append_column("selected", pa.array(reasons == "", type=pa.bool_()))
    out = out.append_column("drop_reason", pa.array(reasons.tolist(), type=pa.string()))
    return out, failures


def reason_counts(drop_reasons: list[str]) -> dict[str, int]:
    """Counts per drop reason, ``near_selected:<id>`` folded into ``near_selected``; "" counted as ``kept``."""
    return dict(sorted(Counter((r.split(":", 1)[0] if r else "kept") for r in drop_reasons).items()))


class SelectStage(Stage):
    name = "select"
    config_cls = SelectConfig
    inputs = ("score",)
    output_prefix = "selected"
    description = "safety threshold + greedy geometric diversity"

    def run_shard(self, task: ShardTask, config: SelectConfig, ctx: RunContext) -> ShardResult:
        path = task.input_path("score")
        table, failures = select_rows(pq.read_table(path), config, source=str(path))
        selected = table.column("selected").to_numpy(zero_copy_only=False)
        human = np.array(table.column("kind").to_pylist(), dtype=object) == HUMAN_KIND
        stats = {
            "rows": table.num_rows,
            "selected_candidates": int((selected & ~human).sum()),
            "selected_human": int((selected & human).sum()),
            "drop_reasons": reason_counts(table.column("drop_reason").to_pylist()),
        }
        return ShardResult(table=table, failures=failures, stats=stats)
