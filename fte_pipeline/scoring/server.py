"""HTTP scoring service with the request / response shapes of the released Curious-VLA reward server.

``fte serve-scorer --run demo`` (or ``--scenes PATH ...``) serves the scenes of a run's ingest shards by token:

* ``GET /ping`` -> ``{"status": "ok"}``
* ``POST /score`` with ``{"token": str, "poses": 8 x [x, y, heading], "verbose": false}`` (ego rear-axle frame
  at t0, metres / radians) -> one flat score dict (below).
* ``POST /score_group`` with ``{"token": str, "poses": B x 8 x 3, "verbose": false}`` -> a list of B dicts,
  scored in one vectorized call.

Score dict keys (released names): ``no_at_fault_collisions`` (NC), ``drivable_area_compliance`` (DAC),
``driving_direction_compliance`` (DDC), ``traffic_light_compliance`` (TLC), ``ego_progress`` (EP),
``time_to_collision_within_bound`` (TTC), ``lane_keeping`` (LK), ``history_comfort`` (HC),
``multiplicative_metrics_prod`` (NC * DAC * DDC * TLC), ``weighted_metrics`` ([EP, TTC, LK, HC, EC]),
``weighted_metrics_array`` (their EPDMS weights), ``pdm_score`` (EPDMS), ``pdms`` (the released raw score
``NC * DAC * (5 EP + 5 TTC + 2 HC) / 12`` over these HEAD sub-scores, NOT the v1.1 PDMS of the score stage)
and ``pdms_scaled`` (SDR, the RL reward). ``verbose: true`` adds ``token`` and ``visual: ""``. Values that are not
computable (NaN) are JSON ``null``.

Errors are JSON ``{"detail": message}``: 400 malformed body / wrong shape / non-finite poses (naming the
field), 404 unknown token or path, 405 wrong method, 408 a body that stalls or headers not complete within
``READ_TIMEOUT_S``, 413 a body
over ``MAX_BODY_BYTES`` (refused from its Content-Length before a byte is read, or once a chunked body passes
the limit), 422 a scene that cannot be scored (no drivable area / route) or a trajectory the scorer rejects
(absurd values).

Served by uvicorn (the ``serve`` extra; the released server runs uvicorn workers under gunicorn) with a
minimal ASGI app, :class:`ScoringApp`: httptools parsing, keep-alive, a listen backlog of ``LISTEN_BACKLOG``,
and ``--workers`` processes forked on the one listening socket after the parent has loaded the scorer and
the cached scenes (:meth:`ScoringService.warm_up`), so the workers share them and answer the first request
at full speed. Each worker scores one request at a time on its event loop (the kernels hold the GIL) while
other connections wait in the kernel's socket buffers; only a token whose scene must be built first (a cache
miss) is scored in a builder thread, so that build does not stall the cached tokens' requests.

With ``--run``, scenes come from the persistent scene cache the ``score`` stage wrote
(``runs/<run>/score/cache``, :mod:`fte_pipeline.scoring.scene_cache`): a request for a cached token is scored
without decoding its scene or building its structures, so a fresh server answers at full speed from its
first request; uncached or stale tokens are decoded and built once, then kept in memory.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import functools
import importlib.util
import json
import logging
import os
import signal
import socket
import threading
from collections import OrderedDict
from http import HTTPStatus
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import pandas as pd

from fte_pipeline.runner import remote
from fte_pipeline.runner.manifest import completed_outputs
from fte_pipeline.runner.storage import is_uri, join_uri, scratch_run_dir
from fte_pipeline.scene.datatypes import NUM_FUTURE, Scene
from fte_pipeline.scene.io import read_scene_tokens, read_scenes
from fte_pipeline.scoring.reward import SDR_VARIANTS, released_pdms, spanning_driving_reward

log = logging.getLogger("fte.serve-scorer")

DEFAULT_PORT = 8901
MAX_GROUP = 4096
#: Largest accepted body: MAX_GROUP trajectories of 24 numbers in full float precision plus slack.
MAX_BODY_BYTES = 4 * 1024 * 1024
#: Seconds a body may stall (408, connection closed) and a keep-alive connection may idle before it is closed.
READ_TIMEOUT_S = 30.0
#: Default memory (MB) for the scenes each worker keeps, and the estimate (MB) of a scene built in memory.
DEFAULT_CACHE_MB = 2048.0
BUILT_SCENE_MB = 5.0
#: Pending connections the kernel queues before refusing (the socketserver default of 5 resets bursts).
LISTEN_BACKLOG = 1024


class RequestError(Exception):
    """A client error: HTTP status plus a message for the ``detail`` field."""

    def __init__(self, status: HTTPStatus, message: str):
        super().__init__(message)
        self.status = status


class SceneNotReady(Exception):
    """The token's structures are neither in memory nor in the scene cache: the scene must be built first."""


class SceneStore:
    """Scenes by token from scene shards: an index of token -> shard, decoded scenes kept in an LRU cache."""

    def __init__(self, shard_paths: Iterable[str | Path], cache_size: int = 256):
        self._where: dict[str, Path] = {}
        for path in shard_paths:
            for token in read_scene_tokens(path):
                self._where.setdefault(token, Path(path))
        self._cache: OrderedDict[str, Scene] = OrderedDict()
        self._cache_size = max(1, int(cache_size))
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._where)

    def __contains__(self, token: object) -> bool:
        return token in self._where

    def tokens(self) -> list[str]:
        """The served tokens, in shard order."""
        return list(self._where)

    def get(self, token: str) -> Scene:
        """The scene of ``token``; KeyError if no shard holds it."""
        with self._lock:
            if token in self._cache:
                self._cache.move_to_end(token)
                return self._cache[token]
        if token not in self._where:
            raise KeyError(token)
        scene = next(read_scenes(self._where[token], tokens=[token]))
        with self._lock:
            self._cache[token] = scene
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return scene


def scene_shards(run_dir: str | Path | None = None, scenes: Iterable[str | Path] = ()) -> list[Path]:
    """Scene shard files from ``--scenes`` paths (files or folders of ``*.parquet``) or a run's ingest stage."""
    paths: list[Path] = []
    for p in map(Path, scenes):
        if p.is_dir():
            paths.extend(sorted(p.glob("*.parquet")))
        elif p.is_file():
            paths.append(p)
        else:
            raise FileNotFoundError(f"--scenes {p}: no such file or folder")
    if run_dir is not None and not paths:
        outputs = completed_outputs(Path(run_dir) / "ingest")
        if outputs is None:
            raise FileNotFoundError(f"{Path(run_dir) / 'ingest'}: no ingest stage; run `fte ingest` first or pass --scenes")
        paths.extend(outputs)
    if not paths:
        raise FileNotFoundError("no scene shards given (use --run or --scenes)")
    return paths


#: Keys of the released score dict, in order, that hold one value each before ``weighted_metrics``.
_LEADING_KEYS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
                 "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
                 "history_comfort", "multiplicative_metrics_prod")


@functools.lru_cache(maxsize=16)
def _row_template(weights: tuple[float, ...]) -> str:
    """The compact JSON text of one released score dict with a ``%s`` per value (17: the leading keys, the 5
    weighted metrics, pdm_score, pdms, pdms_scaled), ``weighted_metrics_array`` filled in."""
    fields = [f'"{k}":%s' for k in _LEADING_KEYS]
    fields.append('"weighted_metrics":[%s,%s,%s,%s,%s]')
    fields.append('"weighted_metrics_array":' + json.dumps(list(weights), separators=(",", ":")))
    fields += ['"pdm_score":%s', '"pdms":%s', '"pdms_scaled":%s']
    return "{" + ",".join(fields) + "}"


def response_body(table: pd.DataFrame | Mapping[str, np.ndarray], weights: list[float], token: str, verbose: bool,
                  group: bool) -> bytes:
    """The JSON response of scored columns (a DataFrame or column -> (K,) arrays): the list of the released flat
    score dicts (``group``) or the first one, as ``json.dumps(..., separators=(",", ":"))`` writes them (floats by
    ``repr``, NaN as null), formatted from one (K, 17) array instead of K dicts.

    Raises:
        ValueError: an infinite value (not JSON; ``json.dumps(allow_nan=False)`` refuses it too).
    """
    c = {name: np.asarray(table[name], dtype=np.float64)
         for name in ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "epdms", "sdr")}
    values = np.stack([c["nc"], c["dac"], c["ddc"], c["tlc"], c["ep"], c["ttc"], c["lk"], c["hc"],
                       c["nc"] * c["dac"] * c["ddc"] * c["tlc"], c["ep"], c["ttc"], c["lk"], c["hc"], c["ec"],
                       c["epdms"], released_pdms(table), c["sdr"]], axis=1)
    flat = values.ravel()
    if np.isinf(flat).any():
        raise ValueError("Out of range float values are not JSON compliant")
    text = list(map(repr, flat.tolist()))
    for i in np.flatnonzero(np.isnan(flat)).tolist():
        text[i] = "null"
    template, n = _row_template(tuple(weights)), values.shape[1]
    rows = [template % tuple(text[i * n:(i + 1) * n]) for i in range(len(values))]
    if verbose:
        extra = ',"token":' + json.dumps(token) + ',"visual":""}'
        rows = [row[:-1] + extra for row in rows]
    return ("[" + ",".join(rows) + "]" if group else rows[0]).encode()


def parse_request(body: bytes, group: bool) -> tuple[str, np.ndarray, bool]:
    """Validates a /score (``group=False``) or /score_group body; returns (token, (B, 8, 3) poses, verbose)."""
    try:
        data = json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RequestError(HTTPStatus.BAD_REQUEST, f"body is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise RequestError(HTTPStatus.BAD_REQUEST, "body must be a JSON object with 'token' and 'poses'")
    token, poses, verbose = data.get("token"), data.get("poses"), data.get("verbose", False)
    if not isinstance(token, str) or not token:
        raise RequestError(HTTPStatus.BAD_REQUEST, "'token' must be a non-empty string")
    if not isinstance(verbose, bool):
        raise RequestError(HTTPStatus.BAD_REQUEST, "'verbose' must be true or false")
    expected = "B x 8 x 3" if group else "8 x 3"
    try:
        array = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RequestError(HTTPStatus.BAD_REQUEST, f"'poses' must be {expected} numbers ([x, y, heading] per pose): {exc}") from exc
    shape = tuple(array.shape)
    if not group:
        array = array[None]
    if array.ndim != 3 or array.shape[1:] != (NUM_FUTURE, 3) or len(array) == 0:
        raise RequestError(HTTPStatus.BAD_REQUEST, f"'poses' must be {expected} (8 poses at 0.5 s of [x, y, heading]), got shape {shape}")
    if len(array) > MAX_GROUP:
        raise RequestError(HTTPStatus.BAD_REQUEST, f"at most {MAX_GROUP} trajectories per request, got {len(array)}")
    bad = np.flatnonzero(~np.isfinite(array).all(axis=(1, 2)))
    if len(bad):
        raise RequestError(HTTPStatus.BAD_REQUEST, f"trajectory {int(bad[0])} has NaN / inf values")
    return token, array, verbose


class ScoringService:
    """Scores requests against a :class:`SceneStore`, one vectorized call per request.

    The scorer's kernels hold the GIL, so one process scores on about one core: :func:`serve` runs
    ``workers`` processes on one listening socket, each scoring its requests one at a time on its event loop.
    """

    def __init__(self, store: SceneStore, variant: str = "pdms", scorer_config: Any = None,
                 cache_dir: str | Path | None = None):
        from fte_pipeline.scoring.config import ScorerConfig

        if variant not in SDR_VARIANTS:
            raise ValueError(f"unknown SDR variant {variant!r}; known: {sorted(SDR_VARIANTS)}")
        self.store, self.variant, self.cache_dir = store, variant, cache_dir
        self.config = scorer_config or ScorerConfig()
        c = self.config
        self.weights = [c.weight_ep, c.weight_ttc, c.weight_lk, c.weight_hc, c.weight_ec]

    def warm_up(self) -> int:
        """Loads the persistent-cache entries of the first served scenes (as many as the scorer's LRU
        keeps) and scores one standing-still trajectory, so the scorer's modules, compiled kernels and
        cached scenes are loaded once, before :func:`serve` forks the workers that then share them, and not by
        the first requests. Returns the number of scenes loaded."""
        from fte_pipeline.scoring.api import scene_context

        tokens, loaded = self.store.tokens(), 0
        for token in tokens[: self.config.pdm_cache_size] if self.cache_dir is not None else ():
            try:
                scene_context(token, self.config, self.cache_dir)
                loaded += 1
            except KeyError:  # not (or not currently) cached: built on its first request
                continue
        for token in tokens[:1]:
            body = json.dumps({"token": token, "poses": np.zeros((NUM_FUTURE, 3)).tolist()}).encode()
            try:
                self.score(body, group=False)
            except RequestError as exc:  # an unscorable first scene still loaded the kernels it reached
                log.info("warm-up on scene %s: %s", token, exc)
        return loaded

    def score(self, body: bytes, group: bool, build: bool = True) -> bytes:
        """The JSON response body of a /score (``group=False``) or /score_group request body: :func:`parse_request`
        then :meth:`score_request` (which raises what it raises)."""
        return self.score_request(parse_request(body, group), group, build)

    def score_request(self, request: tuple[str, np.ndarray, bool], group: bool, build: bool = True) -> bytes:
        """The JSON response body of a parsed request (token, (B, 8, 3) poses, verbose) of :func:`parse_request`.

        Raises:
            RequestError: a 4xx with the reason (unknown token, unscorable scene / trajectory).
            SceneNotReady: ``build`` is False and the token's structures are not in memory nor in the scene
                cache (call again with ``build=True``, off the event loop: decoding and building take ~10-40 ms).
        """
        from fte_pipeline.scoring.api import ScoringInputError, score_columns

        token, poses, verbose = request
        if token not in self.store:
            raise RequestError(HTTPStatus.NOT_FOUND, f"unknown token {token!r} ({len(self.store)} scenes served)")
        try:
            try:  # from memory or the persistent scene cache, without decoding the scene
                table = score_columns(token, poses, config=self.config, cache_dir=self.cache_dir)
            except KeyError:  # not cached (or stale): decode the scene and build its structures
                if not build:
                    raise SceneNotReady(token) from None
                table = score_columns(self.store.get(token), poses, config=self.config)
        except ScoringInputError as exc:
            raise RequestError(HTTPStatus.UNPROCESSABLE_ENTITY, f"scene {token} cannot be scored: {exc}") from exc
        invalid = np.flatnonzero(~table["valid"])
        if len(invalid):
            i = int(invalid[0])
            raise RequestError(HTTPStatus.UNPROCESSABLE_ENTITY, f"trajectory {i} rejected by the scorer: {table['error'][i]}")
        table["sdr"] = spanning_driving_reward(table, self.variant)
        return response_body(table, self.weights, token, verbose, group)


def scenes_in_budget(budget_mb: float, cache_dir: Path | None) -> int:
    """How many scenes fit ``budget_mb`` MB: at the mean size of the entries of the persistent scene cache
    ``cache_dir`` (an upper bound of what a memory-mapped entry keeps resident; those pages are shared by
    every worker), else at BUILT_SCENE_MB per scene built in memory."""
    sizes = [p.stat().st_size for p in cache_dir.glob("*.scene")] if cache_dir is not None else []
    per_scene_mb = float(np.mean(sizes)) / 2**20 if sizes else BUILT_SCENE_MB
    return max(1, int(budget_mb / per_scene_mb))


_ROUTES = "routes: GET /ping, POST /score, POST /score_group"


class ScoringApp:
    """A minimal ASGI application over a :class:`ScoringService` (run by uvicorn, see :func:`serve`).

    The body is read as it streams in: refused with 413 from its ``Content-Length`` before a byte is read, or
    as soon as a chunked body passes ``max_body`` bytes; 408 when the client sends nothing for
    ``read_timeout_s`` mid-body. Both answers close the connection, so neither a stalled nor an oversized body
    holds more than the server's read buffer (64 KB) or the event loop. A token whose scene is not built yet
    (a cache miss) is built and scored in one builder thread, so the event loop keeps answering cached tokens
    meanwhile (it gets the GIL back at least every ``sys.getswitchinterval()``, 5 ms by default).
    """

    def __init__(self, service: ScoringService, max_body: int = MAX_BODY_BYTES, read_timeout_s: float = READ_TIMEOUT_S):
        self.service, self.max_body, self.read_timeout_s = service, max_body, read_timeout_s
        self._builder: concurrent.futures.ThreadPoolExecutor | None = None  # started on first use (after a fork)

    async def _score(self, body: bytes, group: bool) -> bytes:
        """The body parsed once on the event loop, then :meth:`ScoringService.score_request` there for cached
        tokens, in the builder thread for the rest."""
        request = parse_request(body, group)
        try:
            return self.service.score_request(request, group, build=False)
        except SceneNotReady:
            if self._builder is None:
                self._builder = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="scene-builder")
            return await asyncio.get_running_loop().run_in_executor(self._builder, self.service.score_request,
                                                                    request, group)

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":  # lifespan: nothing to set up (the service is built before the fork)
            return
        path, method = scope["path"], scope["method"]
        if path not in ("/ping", "/score", "/score_group"):
            return await _respond(send, HTTPStatus.NOT_FOUND, {"detail": f"no route {method} {path}; {_ROUTES}"})
        if path == "/ping":
            if method in ("GET", "HEAD"):
                return await _respond(send, HTTPStatus.OK, {"status": "ok"})
            return await _respond(send, HTTPStatus.METHOD_NOT_ALLOWED, {"detail": f"{method} {path}: {_ROUTES}"})
        if method != "POST":
            return await _respond(send, HTTPStatus.METHOD_NOT_ALLOWED, {"detail": f"{path} needs POST; {_ROUTES}"})
        length = _content_length(scope)
        if length is not None and not 0 <= length <= self.max_body:  # refused before reading a byte of it
            return await _respond(send, HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                                  {"detail": f"body must be 0..{self.max_body} bytes, Content-Length is {length}"}, close=True)
        try:
            body = await self._body(receive)
        except RequestError as exc:
            return await _respond(send, exc.status, {"detail": str(exc)}, close=True)
        if body is None:  # the client hung up
            return
        try:
            payload = await self._score(body, group=path == "/score_group")
        except RequestError as exc:
            return await _respond(send, exc.status, {"detail": str(exc)})
        except Exception as exc:  # a scorer bug must not kill the worker: report it as a 500
            log.exception("scoring failed")
            return await _respond(send, HTTPStatus.INTERNAL_SERVER_ERROR, {"detail": f"{type(exc).__name__}: {exc}"})
        await _send(send, HTTPStatus.OK, payload)

    async def _body(self, receive: Any) -> bytes | None:
        """The request body (None if the client disconnected); RequestError 413 past ``max_body`` bytes, 408
        when no byte comes for ``read_timeout_s``."""
        parts, size = [], 0
        while True:
            message = await _with_timeout(receive(), self.read_timeout_s)
            if message is None:
                raise RequestError(HTTPStatus.REQUEST_TIMEOUT, f"no body bytes for {self.read_timeout_s:g} s after {size}")
            if message["type"] == "http.disconnect":
                return None
            size += len(message.get("body", b""))
            if size > self.max_body:
                raise RequestError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"body must be 0..{self.max_body} bytes")
            parts.append(message.get("body", b""))
            if not message.get("more_body", False):
                return parts[0] if len(parts) == 1 else b"".join(parts)


async def _with_timeout(awaitable: Any, seconds: float) -> Any:
    """``await awaitable``, or None after ``seconds`` (a timer that cancels this task: no extra task per call,
    the hot path of every request; ``asyncio.timeout`` needs Python 3.11)."""
    task, expired = asyncio.current_task(), []

    def expire() -> None:
        expired.append(True)
        task.cancel()

    timer = asyncio.get_running_loop().call_later(seconds, expire)
    try:
        return await awaitable
    except asyncio.CancelledError:
        if expired:
            return None
        raise
    finally:
        timer.cancel()


def _content_length(scope: dict) -> int | None:
    for name, value in scope["headers"]:
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return -1
    return None


async def _respond(send: Any, status: HTTPStatus, payload: Any, close: bool = False) -> None:
    await _send(send, status, json.dumps(payload, allow_nan=False).encode(), close)


async def _send(send: Any, status: HTTPStatus, body: bytes, close: bool = False) -> None:
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if close:
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": int(status), "headers": headers})
    await send({"type": "http.response.body", "body": body})


def listen_socket(host: str = "127.0.0.1", port: int = DEFAULT_PORT) -> socket.socket:
    """A TCP socket bound to ``host:port`` (port 0 = ephemeral) and listening with a backlog of
    LISTEN_BACKLOG, so bursts of new connections queue instead of being refused or reset."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(LISTEN_BACKLOG)
    sock.set_inheritable(True)
    return sock


@functools.lru_cache(maxsize=None)
def header_timeout_protocol(seconds: float) -> type:
    """uvicorn's httptools protocol with a header deadline: a connection whose request line and headers are not
    complete ``seconds`` after it opened (or after the first byte of its next request) gets 408 and is closed,
    so a client that never finishes its headers cannot hold a connection (uvicorn itself times out only idle
    keep-alive connections and, through :class:`ScoringApp`, stalled bodies)."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    body = json.dumps({"detail": f"request headers not complete after {seconds:g} s"}).encode()
    reply = (b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\nconnection: close\r\n"
             b"content-length: %d\r\n\r\n%s" % (len(body), body))

    class HeaderTimeoutProtocol(HttpToolsProtocol):
        _header_timer: Any = None

        def _arm_header_timer(self) -> None:
            if self._header_timer is None:
                self._header_timer = self.loop.call_later(seconds, self._headers_timed_out)

        def _cancel_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _headers_timed_out(self) -> None:
            self._header_timer = None
            if not self.transport.is_closing():
                self.transport.write(reply)
                self.transport.close()

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            self._arm_header_timer()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._arm_header_timer()

        def on_headers_complete(self) -> None:
            self._cancel_header_timer()
            super().on_headers_complete()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_header_timer()
            super().connection_lost(exc)

    return HeaderTimeoutProtocol


def uvicorn_server(app: ScoringApp, log_level: str = "warning", header_timeout_s: float = READ_TIMEOUT_S) -> Any:
    """A ``uvicorn.Server`` for ``app`` (httptools parser with a ``header_timeout_s`` header deadline, uvloop
    when installed, TCP_NODELAY, keep-alive READ_TIMEOUT_S, no access log); run it with
    ``.run(sockets=[listen_socket(...)])``."""
    import uvicorn

    config = uvicorn.Config(app, http=header_timeout_protocol(float(header_timeout_s)), lifespan="off",
                            access_log=False, log_level=log_level, timeout_keep_alive=int(READ_TIMEOUT_S),
                            backlog=LISTEN_BACKLOG)
    return uvicorn.Server(config)


def serve(app: ScoringApp, sock: socket.socket, workers: int = 1, log_level: str = "warning") -> None:
    """Serves ``app`` on ``sock`` until SIGINT / SIGTERM: in this process for ``workers`` 1, else in
    ``workers`` forked processes that all accept on the one socket (they share the parent's imported
    scorer, compiled kernels and page-cache-backed scene caches)."""
    if workers <= 1:
        uvicorn_server(app, log_level).run(sockets=[sock])
        return
    children = []
    for _ in range(workers):
        pid = os.fork()
        if pid == 0:  # worker: uvicorn handles SIGTERM / SIGINT (graceful shutdown)
            code = 1
            try:
                uvicorn_server(app, log_level).run(sockets=[sock])
                code = 0
            finally:
                os._exit(code)
        children.append(pid)
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        for pid in children:
            os.waitpid(pid, 0)
    except KeyboardInterrupt:
        pass
    finally:
        for pid in children:
            try:
                os.kill(pid, signal.SIGTERM)
                os.waitpid(pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def run_folder(runs_root: str, run: str, pull: bool = True, cache: bool = True) -> Path:
    """The local folder of run ``run``: ``runs_root/run``, or for a run on an object store (``runs_root`` a URI) this
    node's scratch copy, into which ``pull`` downloads the ingest shards and ``cache`` the score stage's scene cache
    where the store holds one (:func:`fte_pipeline.runner.remote.pull_run`)."""
    if not is_uri(runs_root):
        return Path(runs_root) / run
    from fte_pipeline.scoring.stage import CACHE_FOLDER

    uri = join_uri(runs_root, run)
    if not pull:
        return scratch_run_dir(uri)
    return remote.pull_run(uri, ["ingest"], [f"score/{CACHE_FOLDER}"] if cache else [])


def main(argv: list[str] | None = None) -> int:
    """``fte serve-scorer``: serve the scenes of a run (or of --scenes shards) until interrupted."""
    parser = argparse.ArgumentParser(prog="fte serve-scorer", description="HTTP PDM scoring service (Curious-VLA server API)")
    parser.add_argument("--run", default="demo", help="run whose ingest shards hold the scenes (default: demo)")
    parser.add_argument("--runs-root", default="runs",
                        help="folder holding all runs, or an object-store URI (s3://bucket/runs: the run's scenes and "
                             "scene cache are downloaded to this node's scratch folder first) (default: runs)")
    parser.add_argument("--scenes", nargs="+", default=[], help="scene shard files or folders (instead of --run)")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (the released server binds 0.0.0.0)")
    parser.add_argument("--port", type=int, default=int(os.environ.get("REWARD_SERVER_PORT", DEFAULT_PORT)),
                        help="port (default $REWARD_SERVER_PORT or 8901)")
    parser.add_argument("--sdr-variant", choices=sorted(SDR_VARIANTS), default="pdms", help="what pdms_scaled is (default pdms)")
    parser.add_argument("--cache-mb", type=float, default=DEFAULT_CACHE_MB,
                        help="memory for the scenes each worker keeps (LRU), in MB: scenes kept = this / the mean "
                             f"entry of the scene cache (memory-mapped, shared by the workers), else / {BUILT_SCENE_MB:g} "
                             f"MB per scene built in memory (default {DEFAULT_CACHE_MB:g})")
    parser.add_argument("--scene-cache", default=None,
                        help="persistent scene cache folder (default: the run's score/cache, written by `fte score`)")
    parser.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)),
                        help="server processes forked on the one listening socket (default: the usable cores)")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    missing = [m for m in ("uvicorn", "httptools") if importlib.util.find_spec(m) is None]
    if missing:
        print(f"fte serve-scorer: needs {' and '.join(missing)} (the serve extra): pip install 'fte_pipeline[serve]'")
        return 2
    from fte_pipeline.scoring.config import ScorerConfig
    from fte_pipeline.scoring.stage import CACHE_FOLDER

    try:
        run_dir = run_folder(args.runs_root, args.run, pull=not args.scenes, cache=not args.scene_cache)
        shards = scene_shards(run_dir, args.scenes)
    except (FileNotFoundError, RuntimeError) as exc:
        print(f"fte serve-scorer: {exc}")
        return 2
    cache_dir = Path(args.scene_cache) if args.scene_cache else run_dir / "score" / CACHE_FOLDER
    if not cache_dir.is_dir():
        log.info("no scene cache at %s: scenes are built on their first request (run `fte score` to write it)", cache_dir)
        cache_dir = None
    kept = scenes_in_budget(args.cache_mb, cache_dir)
    service = ScoringService(SceneStore(shards, cache_size=kept), args.sdr_variant, ScorerConfig(pdm_cache_size=kept), cache_dir)
    log.info("%d scenes loaded from the scene cache %s", service.warm_up(), cache_dir)
    sock = listen_socket(args.host, args.port)
    host, port = sock.getsockname()[:2]
    log.info("serving %d scenes from %d shards on http://%s:%d with %d workers, each keeping up to %d scenes in memory "
             "(POST /score, POST /score_group, GET /ping)", len(service.store), len(shards), host, port, max(1, args.workers), kept)
    try:
        serve(ScoringApp(service), sock, args.workers, args.log_level.lower())
    finally:
        sock.close()
    return 0
