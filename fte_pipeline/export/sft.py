"""SFT export: LLaMA-Factory sharegpt records with embedded images (curious-vla-formats §1, trainer-formats §1).

One record per exported sample (the human GT and every selected expansion of a scene, so ``id`` repeats):

* ``id``: the scene token (the released converter reads it as the RL ``token``; LLaMA-Factory ignores it),
* ``candidate_id``, ``kind``: provenance of the trajectory (``{token}:human`` / ``human`` for the GT),
* ``images``: one HF Image cell (front camera JPEG, or a rendered BEV PNG, per the export's image policy),
* ``view``: which of the two the image is, "camera" or "bev",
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

from fte_pipeline.cot.answer import dumps, validate_answer
from fte_pipeline.export.hf import IMAGE_LIST_TYPE, with_hf_features
from fte_pipeline.cot.prompt import SYSTEM_PROMPT
from fte_pipeline.scene.trajectory_text import TrajectoryStats, rounding_tolerance, text_to_trajectory, trajectory_to_text

TURN_TYPE = pa.struct([("from", pa.string()), ("value", pa.string())])
SFT_SCHEMA = pa.schema(
    [
        ("id", pa.string()),
        ("candidate_id", pa.string()),
        ("kind", pa.string()),
        ("images", IMAGE_LIST_TYPE),
        ("view", pa.string()),
        ("system", pa.string()),
        ("conversations", pa.list_(TURN_TYPE)),
    ]
)


def render_answer(answer: str, poses: np.ndarray, stats: TrajectoryStats) -> str:
    """The strict JSON answer with ``future_trajectory`` re-rendered from (8, 3) ``poses`` with ``stats``.

    The cot answer must satisfy the released schema (:func:`fte_pipeline.cot.answer.validate_answer`: keys and
    classes in order, vocabularies, no numeric triple in the explanation). Raises ValueError naming the field,
    also if the rendered string does not parse back (released reward-parser rules) within rounding.
    """
    try:
        data = json.loads(answer)
    except json.JSONDecodeError as exc:
        raise ValueError(f"answer: not valid JSON ({exc.msg} at char {exc.pos})") from exc
    validate_answer(data)
    data["future_trajectory"] = trajectory_to_text(poses, stats)
    text = dumps(validate_answer(data))
    back = text_to_trajectory(text, stats)
    if back is None or np.any(np.abs(back - poses) > rounding_tolerance(stats)):
        raise ValueError("future_trajectory: does not parse back to the sample's poses within rounding")
    return text


def sft_record(token: str, candidate_id: str, kind: str, image: dict, prompt: str, answer: str, view: str) -> dict:
    """One sharegpt record (see the module docstring)."""
    return {
        "id": token,
        "candidate_id": candidate_id,
        "kind": kind,
        "images": [image],
        "view": view,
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
