"""Hugging Face ``datasets`` conventions for exported Parquet: Image columns, ``features`` metadata, shard names.

Image cells are ``struct<bytes: binary, path: string>`` (bytes always filled). The Arrow schema carries the
HF ``features`` under the metadata key ``huggingface`` in the datasets-3.x-compatible form (lists as Python
lists ``[feature]``, never the ``"List"`` type of datasets>=4), so ``datasets.load_dataset("parquet", ...)``
decodes images to PIL under datasets 3.x and 5.x alike (trainer-formats §0, §4.1).
"""

from __future__ import annotations

import json

import pyarrow as pa

IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
IMAGE_LIST_TYPE = pa.list_(IMAGE_TYPE)

_VALUE_DTYPES = {
    pa.string(): "string",
    pa.large_string(): "large_string",
    pa.bool_(): "bool",
    pa.int32(): "int32",
    pa.int64(): "int64",
    pa.float32(): "float32",
    pa.float64(): "float64",
    pa.binary(): "binary",
}


def feature_of(tp: pa.DataType, image: bool = False) -> object:
    """The HF feature dict (datasets-3.x form) of an Arrow type; ``image`` marks Image cells."""
    if image:
        if tp == IMAGE_TYPE:
            return {"_type": "Image"}
        if pa.types.is_list(tp) and tp.value_type == IMAGE_TYPE:
            return [{"_type": "Image"}]
        raise TypeError(f"not an image column type: {tp}")
    if tp in _VALUE_DTYPES:
        return {"dtype": _VALUE_DTYPES[tp], "_type": "Value"}
    if pa.types.is_list(tp):
        return [feature_of(tp.value_type)]
    if pa.types.is_struct(tp):
        return {tp.field(i).name: feature_of(tp.field(i).type) for i in range(tp.num_fields)}
    raise TypeError(f"no HF feature for Arrow type {tp}")


def with_hf_features(table: pa.Table, image_columns: tuple[str, ...] = ("images",)) -> pa.Table:
    """``table`` with HF ``features`` metadata for every column (``image_columns`` as Image)."""
    features = {f.name: feature_of(f.type, image=f.name in image_columns) for f in table.schema}
    meta = {b"huggingface": json.dumps({"info": {"features": features}}).encode()}
    return table.replace_schema_metadata(meta)


def image_cell(data: bytes, path: str) -> dict:
    """One HF Image cell: the encoded bytes plus a provenance path."""
    return {"bytes": data, "path": path}


def shard_name(split: str, index: int, count: int) -> str:
    """HF sharded split file name: ``{split}-{index:05d}-of-{count:05d}.parquet``."""
    return f"{split}-{index:05d}-of-{count:05d}.parquet"
