"""Raw logs on an object store (``fte ingest --sources av2:s3://bucket/prefix``), read through a node-local mirror.

Planning lists the store (:meth:`SourceMirror.files_below`, no download) and hands each task the URIs of its logs.
A task pulls only the objects its logs need (:meth:`SourceAdapter.item_objects`: the log's own objects plus
the companions its adapter reads, e.g. a ScenarioNet file's raster and camera folders) into a mirror of the
bucket below ``$FTE_SCRATCH/sources/<scheme>/<bucket>/``, keeping the store's key layout, so the adapters read
local files exactly as in a local run. An object is downloaded to a temporary name and renamed; it is checked
against the listing's size and, where the tag is an MD5 ETag, its MD5; a mirror file that already passes the
checks is not downloaded again (logs shared by tasks on one node are pulled once). Failure records name the
object URIs, not the mirror paths (:meth:`SourceMirror.to_uri`).
"""

from __future__ import annotations

import os
import posixpath
import tempfile
from pathlib import Path

from fte_pipeline.runner.storage import ObjectStore, is_uri, split_uri

#: object key (relative to the bucket) -> (size in bytes, version tag), as :meth:`ObjectStore.listing` gives them.
Listing = dict[str, tuple[int, str]]


class SourceMirror:
    """The node-local copy of the objects of one bucket that ingest tasks read (keys as paths below :attr:`root`)."""

    def __init__(self, uri: str):
        if not is_uri(uri):
            raise ValueError(f"{uri!r} is not an object-store URI")
        self.base, _ = split_uri(uri)
        self.store = ObjectStore(self.base)
        scheme, _, bucket = self.base.partition("://")
        scratch = Path(os.environ.get("FTE_SCRATCH") or Path(tempfile.gettempdir()) / "fte-scratch")
        self.root = scratch / "sources" / scheme / bucket

    def key(self, uri: str) -> str:
        """The key of ``uri`` relative to the bucket."""
        base, key = split_uri(uri)
        if base != self.base:
            raise ValueError(f"{uri} is not in {self.base}")
        return key

    def uri(self, key: str) -> str:
        return f"{self.base}/{key}" if key else self.base

    def local(self, key: str) -> Path:
        """Where the mirror keeps object ``key`` (or the folder of prefix ``key``)."""
        return self.root / key if key else self.root

    def files_below(self, key: str) -> Listing:
        """Every object at or below ``key`` (recursive)."""
        return self.store.listing(key)[0]

    def children(self, key: str) -> tuple[Listing, list[str]]:
        """The objects directly below ``key`` and its sub-folders' keys."""
        return self.store.listing(key, recursive=False)

    def pull(self, objects: Listing) -> None:
        """Makes the mirror hold each object with its listed size (and MD5 ETag), downloading only what it lacks
        (:meth:`ObjectStore.fetch`: FileNotFoundError / ValueError name an object gone or changed since listed)."""
        for key, (size, tag) in sorted(objects.items()):
            self.store.fetch(key, self.local(key), size, tag)

    def to_uri(self, text: str) -> str:
        """``text`` with mirror paths replaced by the URIs of their objects (for failure records)."""
        for root in dict.fromkeys([str(self.root.resolve()), str(self.root)]):
            text = text.replace(root + "/", self.base + "/").replace(root, self.base)
        return text


class Mirrors:
    """One :class:`SourceMirror` (so one store client) per bucket, for as long as the holder lives (an ingest task,
    an adapter): a task's logs in one bucket share its connection instead of opening one per log."""

    def __init__(self) -> None:
        self._by_base: dict[str, SourceMirror] = {}

    def __call__(self, uri: str) -> SourceMirror:
        """The mirror of ``uri``'s bucket."""
        base = split_uri(uri)[0]
        if base not in self._by_base:
            self._by_base[base] = SourceMirror(uri)
        return self._by_base[base]


def relative_keys(listing: Listing, root_key: str) -> list[str]:
    """The listing's keys relative to the prefix ``root_key`` (``""`` for the root itself when it is one object)."""
    if not root_key:
        return sorted(listing)
    return sorted("" if k == root_key else k[len(root_key) + 1:] for k in listing
                  if k == root_key or k.startswith(root_key + "/"))


def join_key(*parts: str) -> str:
    """Bucket-relative keys joined and normalised (``a/b/../c`` -> ``a/c``; ``""`` parts dropped)."""
    joined = posixpath.normpath(posixpath.join(*[p for p in parts if p] or [""]))
    return "" if joined == "." else joined
