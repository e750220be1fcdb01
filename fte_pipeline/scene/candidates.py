"""The candidate-trajectory row schema shared by the expand, score and later stages (docs/architecture.md)."""

from __future__ import annotations

import pyarrow as pa

#: One row per candidate: ``poses`` is (8, 3) x, y, heading in the ego frame at t0, row-major.
CANDIDATE_SCHEMA = pa.schema(
    [
        ("token", pa.string()),
        ("candidate_id", pa.string()),
        ("intent", pa.string()),
        ("kind", pa.string()),
        ("noise_scale", pa.float64()),
        ("sample_index", pa.int32()),
        ("seed", pa.int64()),
        ("poses", pa.list_(pa.float64(), 24)),
    ]
)
CANDIDATE_COLUMNS = tuple(CANDIDATE_SCHEMA.names)
