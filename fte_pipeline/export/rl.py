"""RL export: EasyR1 rows (curious-vla-formats §4, trainer-formats §2) and an optional verl variant (§3).

One row per scene token. EasyR1 columns, the released converter's three plus ``view``:

* ``images``: one HF Image cell (the same image as the SFT record),
* ``problem``: the released user prompt, verbatim, with its single ``<image>`` (no system prompt),
* ``answer``: ``{"token": <scene token>, "gt": <8 x [x, y, heading] human GT poses, metres/radians>,
  "stats_fingerprint": <fingerprint of the stats.json the export normalized with>}`` (the released reward uses
  only ``token``; ``gt`` is logged; the shipped ``reward.py`` checks ``stats_fingerprint``),
* ``view``: "camera" or "bev", the kind of image (extra columns reach EasyR1's batch untouched).

verl columns: ``data_source``, ``prompt`` (``[{"role": "user", "content": problem}]``), ``images``, ``ability``
("driving"), ``reward_model`` (``{"style": "rule", "ground_truth": <the EasyR1 answer struct>}``),
``extra_info`` (``{"split", "index", "token", "view"}``).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from fte_pipeline.export.hf import IMAGE_LIST_TYPE, with_hf_features

ANSWER_TYPE = pa.struct(
    [("token", pa.string()), ("gt", pa.list_(pa.list_(pa.float64()))), ("stats_fingerprint", pa.string())]
)
EASYR1_SCHEMA = pa.schema(
    [("images", IMAGE_LIST_TYPE), ("problem", pa.string()), ("answer", ANSWER_TYPE), ("view", pa.string())]
)
VERL_SCHEMA = pa.schema(
    [
        ("data_source", pa.string()),
        ("prompt", pa.list_(pa.struct([("role", pa.string()), ("content", pa.string())]))),
        ("images", IMAGE_LIST_TYPE),
        ("ability", pa.string()),
        ("reward_model", pa.struct([("style", pa.string()), ("ground_truth", ANSWER_TYPE)])),
        ("extra_info", pa.struct([("split", pa.string()), ("index", pa.int64()), ("token", pa.string()), ("view", pa.string())])),
    ]
)


def easyr1_record(token: str, image: dict, problem: str, gt_poses: np.ndarray, view: str, stats_fingerprint: str) -> dict:
    """One EasyR1 row; ``gt_poses`` is the (8, 3) logged human future."""
    answer = {"token": token, "gt": np.asarray(gt_poses, float).tolist(), "stats_fingerprint": stats_fingerprint}
    return {"images": [image], "problem": problem, "answer": answer, "view": view}


def verl_record(row: dict, split: str, index: int, data_source: str) -> dict:
    """The verl row for an EasyR1 row ``row`` at position ``index`` of ``split``."""
    return {
        "data_source": data_source,
        "prompt": [{"role": "user", "content": row["problem"]}],
        "images": row["images"],
        "ability": "driving",
        "reward_model": {"style": "rule", "ground_truth": row["answer"]},
        "extra_info": {"split": split, "index": index, "token": row["answer"]["token"], "view": row["view"]},
    }


def easyr1_table(rows: list[dict]) -> pa.Table:
    return with_hf_features(pa.Table.from_pylist(rows, schema=EASYR1_SCHEMA))


def verl_table(rows: list[dict]) -> pa.Table:
    return with_hf_features(pa.Table.from_pylist(rows, schema=VERL_SCHEMA))
