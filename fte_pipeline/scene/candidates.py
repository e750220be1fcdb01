"""The candidate-trajectory row schema shared by the expand, score and later stages (docs/architecture.md)."""

from __future__ import annotations

import pyarrow as pa

#: One row per candidate: ``poses`` is (8, 3) x, y, heading in the ego frame at t0, row-major. ``round`` is the
#: search sampler's round (0 for DDIM samples, -1 for the human GT row of the scores) and ``parent`` what the
#: sample was denoised from ("anchor:<name>" or a parent ``candidate_id``; "" for DDIM samples and the human).
CANDIDATE_SCHEMA = pa.schema(
    [
        ("token", pa.string()),
        ("candidate_id", pa.string()),
        ("intent", pa.string()),
        ("kind", pa.string()),
        ("noise_scale", pa.float64()),
        ("sample_index", pa.int32()),
        ("seed", pa.int64()),
        ("round", pa.int32()),
        ("parent", pa.string()),
        ("poses", pa.list_(pa.float64(), 24)),
    ]
)
CANDIDATE_COLUMNS = tuple(CANDIDATE_SCHEMA.names)
#: Columns older candidate shards may lack, with the value they mean (a DDIM sample).
DEFAULTED_COLUMNS = {"round": 0, "parent": ""}


def with_defaults(table: pa.Table) -> pa.Table:
    """``table`` with every missing ``DEFAULTED_COLUMNS`` column added at its default."""
    for name, value in DEFAULTED_COLUMNS.items():
        if name not in table.column_names:
            table = table.append_column(CANDIDATE_SCHEMA.field(name), pa.array([value] * table.num_rows, CANDIDATE_SCHEMA.field(name).type))
    return table
