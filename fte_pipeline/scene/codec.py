"""Columnar codec between dataclass records of numpy arrays and Arrow tables.

A record dataclass (possibly nested, possibly with optional nested members) is flattened into
columns named by dotted paths (``ego.future_poses``). Each numpy array becomes a flat Arrow
list column of its dtype plus a ``<name>.shape`` list<int32> column, so a row decodes back
into a typed, correctly shaped ``np.ndarray`` (never nested Python lists). String arrays are
list<string>. Scalars (str, int, float, bool, bytes) are plain columns. An optional nested
record that is ``None`` is stored as nulls in all its columns.

Used by scene shards and by every later stage whose rows hold arrays (candidates, scores).
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from typing import Any, Iterator

import numpy as np
import pyarrow as pa

SHAPE_SUFFIX = ".shape"

_SCALAR_TYPES = {str: pa.string(), int: pa.int64(), float: pa.float64(), bool: pa.bool_(), bytes: pa.binary()}


@dataclasses.dataclass(frozen=True)
class _Leaf:
    path: str
    kind: str  # "array" | "scalar"
    py_type: Any
    optional_parents: tuple[str, ...]


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


@functools.lru_cache(maxsize=None)
def _leaves(cls: type, prefix: str = "", optional_parents: tuple[str, ...] = ()) -> tuple[_Leaf, ...]:
    hints = typing.get_type_hints(cls)
    out: list[_Leaf] = []
    for f in dataclasses.fields(cls):
        tp, optional = _unwrap_optional(hints[f.name])
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            parents = optional_parents + ((path,) if optional else ())
            out.extend(_leaves(tp, path + ".", parents))
        elif tp is np.ndarray:
            out.append(_Leaf(path, "array", tp, optional_parents))
        elif tp in _SCALAR_TYPES:
            out.append(_Leaf(path, "scalar", tp, optional_parents))
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: unsupported field type {tp!r}")
    return tuple(out)


def column_names(cls: type) -> list[str]:
    """Arrow column names for records of dataclass ``cls``."""
    names = []
    for leaf in _leaves(cls):
        names.append(leaf.path)
        if leaf.kind == "array":
            names.append(leaf.path + SHAPE_SUFFIX)
    return names


def _get(obj: Any, path: str) -> Any:
    for part in path.split("."):
        if obj is None:
            return None
        obj = getattr(obj, part)
    return obj


def _arrow_value_type(values: list[np.ndarray | None], path: str) -> pa.DataType:
    for v in values:
        if v is not None:
            if v.dtype == object or v.dtype.kind in "US":
                return pa.string()
            return pa.from_numpy_dtype(v.dtype)
    raise ValueError(f"column {path!r}: every row is null, cannot infer a type")


def records_to_table(records: list[Any], cls: type, schema: pa.Schema | None = None) -> pa.Table:
    """Encodes dataclass records of type ``cls`` as an Arrow table (one row per record)."""
    columns: dict[str, pa.Array] = {}
    for leaf in _leaves(cls):
        raw = [_get(r, leaf.path) for r in records]
        if leaf.kind == "scalar":
            columns[leaf.path] = pa.array(raw, type=_SCALAR_TYPES[leaf.py_type])
            continue
        arrays = [None if v is None else np.asarray(v) for v in raw]
        if schema is not None and leaf.path in schema.names:
            value_type = schema.field(leaf.path).type.value_type
        else:
            value_type = _arrow_value_type(arrays, leaf.path) if any(a is not None for a in arrays) else pa.float64()
        flat = [None if a is None else (a.reshape(-1).tolist() if value_type == pa.string() else a.reshape(-1)) for a in arrays]
        columns[leaf.path] = pa.array(flat, type=pa.list_(value_type))
        columns[leaf.path + SHAPE_SUFFIX] = pa.array(
            [None if a is None else list(a.shape) for a in arrays], type=pa.list_(pa.int32())
        )
    return pa.table(columns)


def _decode_list_column(col: pa.ChunkedArray | pa.Array) -> list[np.ndarray | None]:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    # ``offsets`` are absolute positions into the (unsliced) child ``values``.
    offsets = arr.offsets.to_numpy()
    values = arr.values
    if pa.types.is_string(values.type) or pa.types.is_large_string(values.type):
        np_values = values.to_numpy(zero_copy_only=False).astype(object, copy=False)
    else:
        np_values = values.to_numpy(zero_copy_only=False)
    valid = arr.is_valid().to_numpy(zero_copy_only=False)
    return [np_values[offsets[i] : offsets[i + 1]].copy() if valid[i] else None for i in range(len(arr))]


@functools.lru_cache(maxsize=None)
def _fields(cls: type) -> tuple[tuple[str, type, bool], ...]:
    """(name, type, optional?) of each field of the dataclass ``cls`` (resolved once per class)."""
    hints = typing.get_type_hints(cls)
    return tuple((f.name, *_unwrap_optional(hints[f.name])) for f in dataclasses.fields(cls))


def _build(cls: type, values: dict[str, Any], prefix: str = "") -> Any:
    kwargs = {}
    for name, tp, optional in _fields(cls):
        path = f"{prefix}{name}"
        if dataclasses.is_dataclass(tp):
            if optional and values.get(("__null__", path), False):
                kwargs[name] = None
            else:
                kwargs[name] = _build(tp, values, path + ".")
        else:
            kwargs[name] = values[path]
    return cls(**kwargs)


def table_to_records(table: pa.Table, cls: type) -> Iterator[Any]:
    """Decodes rows of ``table`` back into ``cls`` records with typed numpy arrays."""
    leaves = _leaves(cls)
    missing = [leaf.path for leaf in leaves if leaf.path not in table.column_names]
    if missing:
        raise KeyError(f"table lacks columns for {cls.__name__}: {missing[:5]}")
    decoded: dict[str, list[Any]] = {}
    for leaf in leaves:
        if leaf.kind == "scalar":
            decoded[leaf.path] = table.column(leaf.path).to_pylist()
        else:
            flat = _decode_list_column(table.column(leaf.path))
            shapes = table.column(leaf.path + SHAPE_SUFFIX).to_pylist()
            decoded[leaf.path] = [None if v is None else v.reshape(s) for v, s in zip(flat, shapes)]
    optional_roots = sorted({p for leaf in leaves for p in leaf.optional_parents})
    for i in range(table.num_rows):
        row: dict[Any, Any] = {path: col[i] for path, col in decoded.items()}
        for root in optional_roots:
            row[("__null__", root)] = all(
                row[leaf.path] is None for leaf in leaves if root in leaf.optional_parents
            )
        yield _build(cls, row)


def poses_to_arrow(poses: np.ndarray) -> pa.FixedSizeListArray:
    """(K, 8, 3) trajectories -> a fixed_size_list<float64>[24] column (row-major x, y, heading)."""
    poses = np.ascontiguousarray(poses, dtype=np.float64)
    k = poses.shape[0]
    width = int(np.prod(poses.shape[1:]))
    return pa.FixedSizeListArray.from_arrays(pa.array(poses.reshape(-1)), width) if k else pa.array([], type=pa.list_(pa.float64(), width))


def arrow_to_poses(column: pa.Array | pa.ChunkedArray, num_poses: int = 8) -> np.ndarray:
    """Inverse of :func:`poses_to_arrow`: a fixed-size list column -> (K, num_poses, 3) float64."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    flat = arr.flatten().to_numpy(zero_copy_only=False)
    return flat.reshape(len(arr), num_poses, 3).astype(np.float64, copy=False)
