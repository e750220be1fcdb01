"""Run folders on object stores (``s3://bucket/prefix``, ``gs://…``): a thin layer over ``pyarrow.fs``.

A run whose root is a URI lives in the store; every process works on a node-local *scratch* copy
(:func:`scratch_run_dir`) and moves whole files between the two: :meth:`ObjectStore.get` downloads
into a temporary local name and renames it, :meth:`ObjectStore.put` uploads to a temporary key and
then moves it to its final key. On S3 a single PUT is already all-or-nothing, so the final key holds
either the old or the new object, never a part; what makes a shard *done* is its manifest entry,
written after the object (see docs/scaling.md, "What atomic means").

Credentials and endpoints come from the store's usual environment (``AWS_ACCESS_KEY_ID``,
``AWS_ENDPOINT_URL``, ``GOOGLE_APPLICATION_CREDENTIALS`` …). Schemes pyarrow does not know are opened
through fsspec when it has a driver for them.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
import uuid
from pathlib import Path

import pyarrow.fs as pafs

_BLOCK = 1 << 20
_MD5 = re.compile(r"^[0-9a-f]{32}$")


def is_uri(location: str | Path) -> bool:
    """Whether ``location`` names an object store (``scheme://…`` other than ``file://``)."""
    text = str(location)
    return "://" in text and not text.startswith("file://")


def join_uri(root: str, *parts: str) -> str:
    """``root`` and ``parts`` joined with single slashes (``Path`` would fold ``s3://`` to ``s3:/``)."""
    return "/".join([root.rstrip("/"), *(p.strip("/") for p in parts if p)])


def split_uri(uri: str) -> tuple[str, str]:
    """``"s3://bucket/a/b"`` -> (``"s3://bucket"``, ``"a/b"``): the bucket's URI and the key below it."""
    scheme, _, rest = uri.partition("://")
    bucket, _, key = rest.partition("/")
    return f"{scheme}://{bucket}", key.strip("/")


def uri_fingerprint(uri: str, stores: dict[str, "ObjectStore"]) -> str:
    """:meth:`ObjectStore.fingerprint` of the object or prefix ``uri`` (``stores``: one client per bucket, reused)."""
    base, key = split_uri(uri)
    if base not in stores:
        stores[base] = ObjectStore(base)
    return stores[base].fingerprint(key)


def local_matches(local: Path, size: int, tag: str) -> bool:
    """Whether the local file ``local`` holds the object listed with ``size`` and ``tag`` (:meth:`ObjectStore.listing`):
    same size and, where the tag is an MD5 ETag (a single-part S3 upload), the same MD5."""
    if not local.is_file() or local.stat().st_size != size:
        return False
    if not _MD5.match(tag):
        return True
    h = hashlib.md5()
    with open(local, "rb") as fh:
        while block := fh.read(_BLOCK):
            h.update(block)
    return h.hexdigest() == tag


def _filesystem(uri: str) -> tuple[pafs.FileSystem, str]:
    try:
        return pafs.FileSystem.from_uri(uri)
    except (ValueError, OSError) as exc:  # a scheme pyarrow lacks: try fsspec
        try:
            import fsspec
        except ImportError:
            raise ValueError(f"{uri}: no pyarrow file system for this scheme and fsspec is not installed") from exc
        fs, path = fsspec.core.url_to_fs(uri)
        return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), path


def scratch_run_dir(uri: str) -> Path:
    """The node-local working copy of the run at ``uri``: ``$FTE_SCRATCH`` (else the temp folder)/fte-scratch/<hash>."""
    base = Path(os.environ.get("FTE_SCRATCH") or Path(tempfile.gettempdir()) / "fte-scratch")
    digest = hashlib.sha256(uri.rstrip("/").encode()).hexdigest()[:16]
    return base / digest / uri.rstrip("/").rsplit("/", 1)[-1]


class ObjectStore:
    """Files below ``uri``, addressed by paths relative to it (``"score/_manifest.json"``)."""

    def __init__(self, uri: str):
        self.uri = uri.rstrip("/")
        self.fs, self.root = _filesystem(self.uri)
        self.scheme = self.uri.split("://", 1)[0]

    def __reduce__(self):  # Ray and process pools ship the URI, not a live connection
        return (ObjectStore, (self.uri,))

    def _s3_client(self):
        """A boto3 S3 client (endpoint and credentials from the environment), or None without boto3 / off S3."""
        if self.scheme != "s3":
            return None
        if not hasattr(self, "_boto3"):
            try:
                import boto3
            except ImportError:
                self._boto3 = None
            else:
                self._boto3 = boto3.client("s3")
        return self._boto3

    def key(self, rel: str) -> str:
        return f"{self.root.rstrip('/')}/{rel.strip('/')}"

    def _info(self, rel: str) -> pafs.FileInfo:
        return self.fs.get_file_info(self.key(rel))

    def is_file(self, rel: str) -> bool:
        return self._info(rel).type == pafs.FileType.File

    def size(self, rel: str) -> int | None:
        info = self._info(rel)
        return info.size if info.type == pafs.FileType.File else None

    def list_files(self, rel: str = "") -> list[str]:
        """Every file at or below ``rel`` (recursive), as paths relative to the run, sorted (``listing``'s keys)."""
        return list(self.listing(rel)[0])

    def listing(self, rel: str = "", recursive: bool = True) -> tuple[dict[str, tuple[int, str]], list[str]]:
        """The objects at or below ``rel`` and, when not ``recursive``, the sub-folders directly below it.

        Returns ``({path relative to the store root: (size in bytes, version tag)}, [sub-folder paths])``. The tag is
        the S3 ETag (the MD5 of the bytes for a single-part upload; through boto3) where available, else the
        modification time in ns. One LIST request per 1,000 objects; nothing is downloaded; folder markers (empty
        ``…/`` objects) are not files.
        """
        base = self.key(rel) if rel else self.root.rstrip("/")
        prefix = self.root.rstrip("/") + "/"
        files: dict[str, tuple[int, str]] = {}
        dirs: list[str] = []
        client = self._s3_client()
        if client is not None:
            bucket, _, key = base.partition("/")
            args = {"Bucket": bucket, "Prefix": key + "/" if key else ""}
            if not recursive:
                args["Delimiter"] = "/"
            if key:  # ``rel`` may name one object
                try:
                    head = client.head_object(Bucket=bucket, Key=key)
                    files[base[len(prefix):]] = (int(head["ContentLength"]), str(head["ETag"]).strip('"'))
                except client.exceptions.ClientError:
                    pass
            for page in client.get_paginator("list_objects_v2").paginate(**args):
                for obj in page.get("Contents", []):
                    if obj["Key"].endswith("/"):
                        continue  # a folder marker (pyarrow writes them), no file
                    files[f"{bucket}/{obj['Key']}"[len(prefix):]] = (int(obj["Size"]), str(obj["ETag"]).strip('"'))
                dirs += [f"{bucket}/{p['Prefix'].rstrip('/')}"[len(prefix):] for p in page.get("CommonPrefixes", [])]
            return dict(sorted(files.items())), sorted(dirs)
        info = self.fs.get_file_info(base)
        if info.type == pafs.FileType.File:  # ``rel`` names one object: nothing to list below it
            return {base[len(prefix):]: (info.size, str(info.mtime_ns))}, []
        for i in self.fs.get_file_info(pafs.FileSelector(base, recursive=recursive, allow_not_found=True)):
            if i.type == pafs.FileType.File:
                files[i.path[len(prefix):]] = (i.size, str(i.mtime_ns))
            elif i.type == pafs.FileType.Directory and not recursive:
                dirs.append(i.path[len(prefix):])
        return dict(sorted(files.items())), sorted(dirs)

    def fingerprint(self, rel: str = "") -> str:
        """sha256 of the listing at or below ``rel`` (paths, sizes, version tags): changes when an object does."""
        files, _ = self.listing(rel)
        if not files:
            raise FileNotFoundError(f"{self.uri}/{rel}: no such object or prefix in the store")
        return hashlib.sha256("".join(f"{k}\t{n}\t{t}\n" for k, (n, t) in files.items()).encode()).hexdigest()

    def read_bytes(self, rel: str) -> bytes | None:
        """The object's bytes, or None when it does not exist."""
        try:
            with self.fs.open_input_stream(self.key(rel)) as fh:
                return fh.read()
        except FileNotFoundError:
            return None

    def sha256(self, rel: str) -> str | None:
        """sha256 of the object, streamed (None when it does not exist)."""
        h = hashlib.sha256()
        try:
            with self.fs.open_input_stream(self.key(rel)) as fh:
                while block := fh.read(_BLOCK):
                    h.update(block)
        except FileNotFoundError:
            return None
        return h.hexdigest()

    def get(self, rel: str, local: Path) -> Path:
        """Downloads ``rel`` to ``local`` (temporary name, then rename: a local reader never sees a part)."""
        local.parent.mkdir(parents=True, exist_ok=True)
        tmp = local.with_name(f".{local.name}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            with self.fs.open_input_stream(self.key(rel)) as src, open(tmp, "wb") as dst:
                while block := src.read(_BLOCK):
                    dst.write(block)
            os.replace(tmp, local)
        finally:
            tmp.unlink(missing_ok=True)
        return local

    def fetch(self, rel: str, local: Path, size: int, tag: str) -> bool:
        """Makes ``local`` hold the object ``rel`` listed with ``size`` and ``tag`` (:meth:`listing`): downloads it
        unless ``local`` already matches (:func:`local_matches`) and checks the download; True when it downloaded.

        Raises FileNotFoundError when the object is gone, ValueError when the downloaded bytes do not match the
        listing (the object was rewritten since it was listed).
        """
        if local_matches(local, size, tag):
            return False
        try:
            self.get(rel, local)
        except FileNotFoundError:
            raise FileNotFoundError(f"{self.uri}/{rel}: listed, but gone from the store when read") from None
        if not local_matches(local, size, tag):
            local.unlink(missing_ok=True)
            raise ValueError(f"{self.uri}/{rel}: downloaded bytes differ from the listing (size {size}, tag {tag}): "
                             "rewritten while this run read it")
        return True

    def mirror(self, rel: str, local: Path) -> int:
        """Makes the folder ``local`` hold every object below ``rel`` (:meth:`fetch`); returns how many it downloaded.
        Local files the store lacks are left alone."""
        files, _ = self.listing(rel)
        return sum(self.fetch(key, local / key[len(rel):].lstrip("/") if rel else local / key, size, tag)
                   for key, (size, tag) in files.items())

    def put_bytes(self, rel: str, data: bytes) -> None:
        """Uploads ``data`` to a temporary key beside ``rel``, then moves it to ``rel``."""
        tmp = self._tmp_key(rel)
        try:
            with self.fs.open_output_stream(self.key(tmp)) as fh:
                fh.write(data)
            self.fs.move(self.key(tmp), self.key(rel))
        except BaseException:
            self.delete(tmp)
            raise

    def put(self, local: Path, rel: str) -> None:
        """Uploads the local file ``local`` to ``rel`` through a temporary key (see :meth:`put_bytes`)."""
        tmp = self._tmp_key(rel)
        try:
            with open(local, "rb") as src, self.fs.open_output_stream(self.key(tmp)) as dst:
                while block := src.read(_BLOCK):
                    dst.write(block)
            self.fs.move(self.key(tmp), self.key(rel))
        except BaseException:
            self.delete(tmp)
            raise

    def _tmp_key(self, rel: str) -> str:
        head, _, name = rel.rpartition("/")
        return f"{head}/.{name}.{uuid.uuid4().hex[:8]}.tmp" if head else f".{name}.{uuid.uuid4().hex[:8]}.tmp"

    def delete(self, rel: str) -> None:
        try:
            self.fs.delete_file(self.key(rel))
        except FileNotFoundError:
            pass

    def create_exclusive(self, rel: str, data: bytes) -> str | None:
        """Creates ``rel`` only if it does not exist; returns the new object's version tag, None when it existed.

        On S3 this is a conditional PUT (``If-None-Match: *``, through boto3): of two racing creators exactly one
        wins, and the tag is the object's ETag. Where that is unavailable (no boto3, another scheme) it is
        check-then-put: two creators that race within one round trip can both win (docs/scaling.md says so), and
        the tag is the content's sha256 (:meth:`read_tagged`).
        """
        client = self._s3_client()
        if client is not None:
            bucket, _, key = self.key(rel).partition("/")
            try:
                return str(client.put_object(Bucket=bucket, Key=key, Body=data, IfNoneMatch="*")["ETag"]).strip('"')
            except client.exceptions.ClientError as exc:
                if exc.response.get("Error", {}).get("Code") in ("PreconditionFailed", "ConditionalRequestConflict"):
                    return None
                raise
        if self.is_file(rel):
            return None
        self.put_bytes(rel, data)
        return _content_tag(data)

    def read_tagged(self, rel: str) -> tuple[bytes, str] | None:
        """The object's bytes and version tag (the ETag on S3 through boto3, else the content's sha256), or None."""
        client = self._s3_client()
        if client is None:
            data = self.read_bytes(rel)
            return None if data is None else (data, _content_tag(data))
        bucket, _, key = self.key(rel).partition("/")
        try:
            reply = client.get_object(Bucket=bucket, Key=key)
        except client.exceptions.NoSuchKey:
            return None
        return reply["Body"].read(), str(reply["ETag"]).strip('"')

    def delete_if_match(self, rel: str, tag: str) -> bool:
        """Deletes ``rel`` only while it is the version ``tag`` (:meth:`create_exclusive`, :meth:`read_tagged`);
        True when this call deleted it.

        On S3 (through boto3) one conditional DELETE (``If-Match: <ETag>``): atomic, so an object rewritten since
        (another writer's) is never deleted. Elsewhere read, compare, delete: a rewrite between the read and the
        delete is lost (docs/scaling.md, "Locks").
        """
        client = self._s3_client()
        if client is None:
            found = self.read_tagged(rel)
            if found is None or found[1] != tag:
                return False
            self.delete(rel)
            return True
        bucket, _, key = self.key(rel).partition("/")
        try:
            client.delete_object(Bucket=bucket, Key=key, IfMatch=tag)
            return True
        except client.exceptions.ClientError as exc:
            if exc.response.get("Error", {}).get("Code") in ("PreconditionFailed", "NoSuchKey", "404",
                                                              "ConditionalRequestConflict"):
                return False
            raise


def _content_tag(data: bytes) -> str:
    return "sha256:" + hashlib.sha256(data).hexdigest()
