"""SFT export: LLaMA-Factory sharegpt records with embedded images (curious-vla-formats §1, trainer-formats §1).

One record per exported sample (the human GT and every selected expansion of a scene, so ``id`` repeats):

* ``id``: the scene token (the released converter reads it as the RL ``token``; LLaMA-Factory ignores it),
* ``candidate_id``, ``kind``: provenance of the trajectory (``{token}:human`` / ``human`` for the GT),
* ``images``: one HF Image cell (front camera JPEG, or a rendered BEV PNG for scenes without a camera),
* ``system``: "You are an expert driver.",
* ``conversations``: ``[{"from": "human", "value": <released prompt with one <image>>},
  {"from": "gpt", "value": <strict JSON answer>}]``.

The answer's ``future_trajectory`` is re-rendered here from the sample's poses with the run's stats, so the
normalized string always matches the exported ``stats.json``.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa

from fte_pipeline.export.hf import IMAGE_LIST_TYPE, with_hf_features
from fte_pipeline.export.prompt import CRITICAL_OBJECT_CLASSES, SYSTEM_PROMPT
from fte_pipeline.export.trajectory_text import (
    TrajectoryStats,
    find_numeric_triples,
    rounding_tolerance,
    text_to_trajectory,
    trajectory_to_text,
)

#: The released answer fields and types (``EXPECTED_FIELDS`` of the released reward), in the released order.
ANSWER_FIELDS: dict[str, type] = {
    "critical_objects": dict,
    "explanation": str,
    "meta_behaviour": dict,
    "future_trajectory": str,
}
TURN_TYPE = pa.struct([("from", pa.string()), ("value", pa.string())])
SFT_SCHEMA = pa.schema(
    [
        ("id", pa.string()),
        ("candidate_id", pa.string()),
        ("kind", pa.string()),
        ("images", IMAGE_LIST_TYPE),
        ("system", pa.string()),
        ("conversations", pa.list_(TURN_TYPE)),
    ]
)


def render_answer(answer: str, poses: np.ndarray, stats: TrajectoryStats) -> str:
    """The strict JSON answer with ``future_trajectory`` re-rendered from (8, 3) ``poses`` with ``stats``.

    Keys are put in the released order with default ``json.dumps`` separators. Raises ValueError (naming the
    field) if the answer is not a JSON object with exactly the released fields and types, if the 12 critical
    objects are not all "yes"/"no", if any text outside the trajectory holds a numeric triple (the released eval
    parser would read it as a pose), or if the rendered string does not parse back within rounding.
    """
    try:
        data = json.loads(answer)
    except json.JSONDecodeError as exc:
        raise ValueError(f"answer: not valid JSON ({exc})") from exc
    if not isinstance(data, dict) or set(data) != set(ANSWER_FIELDS):
        got = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"answer: fields must be {list(ANSWER_FIELDS)}, got {got}")
    for key, tp in ANSWER_FIELDS.items():
        if not isinstance(data[key], tp):
            raise ValueError(f"answer.{key}: expected {tp.__name__}, got {type(data[key]).__name__}")
    objects = data["critical_objects"]
    if list(objects) != list(CRITICAL_OBJECT_CLASSES) or any(v not in ("yes", "no") for v in objects.values()):
        raise ValueError("answer.critical_objects: must be the 12 released classes in order, each 'yes' or 'no'")
    ordered = {key: data[key] for key in ANSWER_FIELDS}
    ordered["future_trajectory"] = ""
    if find_numeric_triples(json.dumps(ordered)):
        raise ValueError("answer.explanation: contains a numeric triple the released eval parser would read as a pose")
    ordered["future_trajectory"] = trajectory_to_text(poses, stats)
    text = json.dumps(ordered)
    back = text_to_trajectory(text, stats)
    if back is None or np.any(np.abs(back - poses) > rounding_tolerance(stats)):
        raise ValueError("answer.future_trajectory: does not parse back to the sample's poses within rounding")
    return text


def sft_record(token: str, candidate_id: str, kind: str, image: dict, prompt: str, answer: str) -> dict:
    """One sharegpt record (see the module docstring)."""
    return {
        "id": token,
        "candidate_id": candidate_id,
        "kind": kind,
        "images": [image],
        "system": SYSTEM_PROMPT,
        "conversations": [{"from": "human", "value": prompt}, {"from": "gpt", "value": answer}],
    }


def sft_table(records: list[dict]) -> pa.Table:
    """Records -> an Arrow table with HF features metadata (images decode to PIL)."""
    return with_hf_features(pa.Table.from_pylist(records, schema=SFT_SCHEMA))


def dataset_info_entry(folder: str) -> dict:
    """The LLaMA-Factory ``dataset_info.json`` entry for the SFT shard folder (relative to ``dataset_dir``)."""
    return {
        "file_name": folder,
        "formatting": "sharegpt",
        "columns": {"messages": "conversations", "images": "images", "system": "system"},
        "tags": {"role_tag": "from", "content_tag": "value", "user_tag": "human", "assistant_tag": "gpt"},
    }
