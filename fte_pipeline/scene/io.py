"""Scene shards on disk: Parquet files of canonical scenes, one row per scene."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from fte_pipeline.scene.codec import records_to_table, table_to_records
from fte_pipeline.scene.datatypes import Scene

SCENE_SCHEMA_VERSION = "1"


def scenes_to_table(scenes: list[Scene]) -> pa.Table:
    """Encodes scenes as an Arrow table (one row per scene, see docs/data-model.md)."""
    table = records_to_table(scenes, Scene)
    return table.replace_schema_metadata({b"fte.record": b"Scene", b"fte.schema_version": SCENE_SCHEMA_VERSION.encode()})


def table_to_scenes(table: pa.Table) -> Iterator[Scene]:
    """Decodes an Arrow table of scenes back into ``Scene`` objects with typed numpy arrays."""
    return table_to_records(table, Scene)


def read_scenes(path: str | Path, tokens: Iterable[str] | None = None) -> Iterator[Scene]:
    """Yields the scenes of one shard, optionally only those whose token is in ``tokens``.

    Reads one row group at a time, so memory is bounded by the row-group size.
    """
    wanted = None if tokens is None else set(tokens)
    pf = pq.ParquetFile(str(path))
    for rg in range(pf.num_row_groups):
        table = pf.read_row_group(rg)
        if wanted is not None:
            keep = [i for i, t in enumerate(table.column("token").to_pylist()) if t in wanted]
            if not keep:
                continue
            table = table.take(keep)
        yield from table_to_scenes(table)


def read_scene_tokens(path: str | Path) -> list[str]:
    """The tokens of one shard, in row order, without decoding the scenes."""
    return pq.read_table(str(path), columns=["token"]).column("token").to_pylist()
