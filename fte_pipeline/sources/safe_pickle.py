"""A restricted unpickler for dataset pickles (ScenarioNet scenarios, mmdetection3d info files).

Plain :func:`pickle.load` runs arbitrary code (any importable callable can be named by a pickle and
called through ``REDUCE``). :func:`load_pickle` only resolves an allow-list of globals: the numpy
pieces that arrays, dtypes and scalars need to be rebuilt, plain builtins containers and scalars,
``_codecs.encode`` restricted to latin-1 (protocol-2 pickles store ``bytes`` that way), and
``collections.defaultdict`` / ``collections.OrderedDict`` rebuilt as plain dicts (a defaultdict only
with a builtins container or scalar type as its factory, which is never called).

Audited against what current ScenarioNet / MetaDrive write (``ScenarioDescription.to_dict()``
scenario files, ``dataset_summary.pkl``, ``dataset_mapping.pkl``): numpy arrays and scalars,
builtins containers, and ``metadata.number_summary.num_moving_objects_each_type``, a
``defaultdict(int)`` (format v1.2 and later). Any other global raises :class:`UnsafePickleError`
naming the file and the refused class before anything is called; a damaged file raises
:class:`CorruptPickleError`.
"""

from __future__ import annotations

import builtins
import codecs
import io
import pickle
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fte_pipeline.sources.base import SourceError


class UnsafePickleError(SourceError):
    """The pickle names a global outside the allow-list (nothing from it was executed)."""


class CorruptPickleError(SourceError):
    """The pickle is truncated or malformed."""


def _latin1_encode(text: str, encoding: str = "utf-8", errors: str = "strict") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it for ``bytes``; only latin-1 is admitted."""
    if codecs.lookup(encoding).name != "iso8859-1":
        raise pickle.UnpicklingError(f"_codecs.encode with encoding {encoding!r} is not allowed (only latin-1)")
    return codecs.encode(text, "latin-1", errors)


def _numpy_core(attr_path: str) -> Callable[..., Any]:
    """Resolves ``multiarray._reconstruct``-style names inside numpy's core package (numpy 1 or 2)."""
    core = getattr(np, "_core", None) or np.core
    obj: Any = core
    for part in attr_path.split("."):
        obj = getattr(obj, part)
    return obj


def _plain_dict(*args: Any) -> dict:
    """``OrderedDict(...)`` rebuilt as a dict (the pickle then fills it with SETITEMS)."""
    return dict(*args)


#: default factories a pickled defaultdict may name: types whose call builds an empty value.
_SAFE_FACTORIES = (int, float, str, bool, list, dict, tuple, set, frozenset, bytes, bytearray, complex)


def _defaultdict_as_dict(factory: Any = None, *args: Any) -> dict:
    """``defaultdict(factory, ...)`` rebuilt as a plain dict; the factory must be None or a builtins type."""
    if factory is not None and not any(factory is t for t in _SAFE_FACTORIES):
        raise pickle.UnpicklingError(f"collections.defaultdict with default factory {factory!r} is not allowed")
    return dict(*args)


_BUILTIN_NAMES = ("dict", "list", "tuple", "set", "frozenset", "bytearray", "bytes", "str", "int", "float", "bool", "complex")
_NUMPY_CORE_NAMES = ("multiarray._reconstruct", "multiarray.scalar", "numeric._frombuffer")


def _allow_list() -> dict[tuple[str, str], Callable[[], Any]]:
    """(module, name) -> lazy resolver of every admitted global."""
    allowed: dict[tuple[str, str], Callable[[], Any]] = {}
    for name in _BUILTIN_NAMES:
        allowed[("builtins", name)] = lambda name=name: getattr(builtins, name)
        allowed[("__builtin__", name)] = lambda name=name: getattr(builtins, name)
    for dotted in _NUMPY_CORE_NAMES:
        module, _, name = dotted.rpartition(".")
        for package in ("numpy.core", "numpy._core"):
            allowed[(f"{package}.{module}", name)] = lambda dotted=dotted: _numpy_core(dotted)
    allowed[("__builtin__", "long")] = lambda: int  # protocols 0-2 name int so
    allowed[("numpy", "ndarray")] = lambda: np.ndarray
    allowed[("numpy", "dtype")] = lambda: np.dtype
    for dtype_class in ("Float64DType", "Float32DType", "Float16DType", "Int64DType", "Int32DType", "Int16DType",
                        "Int8DType", "UInt64DType", "UInt32DType", "UInt16DType", "UInt8DType", "BoolDType",
                        "StrDType", "BytesDType", "ObjectDType"):
        allowed[("numpy.dtypes", dtype_class)] = lambda dtype_class=dtype_class: getattr(np.dtypes, dtype_class)
    allowed[("_codecs", "encode")] = lambda: _latin1_encode
    allowed[("collections", "defaultdict")] = lambda: _defaultdict_as_dict
    allowed[("collections", "OrderedDict")] = lambda: _plain_dict
    return allowed


_ALLOWED = _allow_list()


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, origin: str):
        super().__init__(file)
        self._origin = origin

    def find_class(self, module: str, name: str) -> Any:
        resolver = _ALLOWED.get((module, name))
        if resolver is None:
            raise UnsafePickleError(
                self._origin, f"refused class {module}.{name}: only numpy arrays/dtypes/scalars, builtins containers and "
                "collections.defaultdict/OrderedDict (as plain dicts) are allowed"
            )
        return resolver()

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(self._origin, f"refused persistent id {pid!r}")


def loads_pickle(data: bytes, origin: str | Path = "<bytes>") -> Any:
    """Unpickles ``data`` with the allow-list; ``origin`` names the source in errors."""
    try:
        return _RestrictedUnpickler(io.BytesIO(data), str(origin)).load()
    except SourceError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, KeyError, IndexError, AttributeError,
            UnicodeDecodeError, LookupError, MemoryError, OverflowError) as exc:
        raise CorruptPickleError(origin, f"corrupt or truncated pickle ({type(exc).__name__}: {exc})") from None


def load_pickle(path: str | Path) -> Any:
    """Reads and unpickles the file at ``path`` with the allow-list (never plain ``pickle.load``)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SourceError(path, f"cannot read pickle: {exc}") from None
    return loads_pickle(data, path)
