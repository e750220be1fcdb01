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

Errors are JSON ``{"detail": message}``: 400 malformed body / wrong shape / non-finite poses, 404 unknown
token or path, 405 wrong method, 411 a body without Content-Length, 413 body too large (over
``MAX_BODY_BYTES``, refused from its Content-Length before reading it), 422 a scene that cannot be scored (no
drivable area / route) or a trajectory the scorer rejects (absurd values). Standard library only
(``ThreadingHTTPServer`` with a listen backlog of ``LISTEN_BACKLOG`` and a ``READ_TIMEOUT_S`` socket timeout, so
a stalled or oversized body costs neither a thread forever nor memory; ``--workers`` processes pre-forked on
the one listening socket, as the released server runs several gunicorn workers).

With ``--run``, scenes come from the persistent scene cache the ``score`` stage wrote
(``runs/<run>/score/cache``, :mod:`fte_pipeline.scoring.scene_cache`): a request for a cached token is scored
without decoding its scene or building its structures, so a fresh server answers at full speed from its
first request; uncached or stale tokens are decoded and built once, then kept in memory.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import socket
import threading
from collections import OrderedDict
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import pandas as pd

from fte_pipeline.runner.manifest import completed_outputs
from fte_pipeline.scene.datatypes import NUM_FUTURE, Scene
from fte_pipeline.scene.io import read_scene_tokens, read_scenes
from fte_pipeline.scoring.reward import SDR_VARIANTS, released_pdms, spanning_driving_reward

log = logging.getLogger("fte.serve-scorer")

DEFAULT_PORT = 8901
MAX_GROUP = 4096
#: Largest accepted body: MAX_GROUP trajectories of 24 numbers in full float precision plus slack.
MAX_BODY_BYTES = 4 * 1024 * 1024
READ_CHUNK = 64 * 1024
#: Seconds a connection may stall (headers or body) before the server drops it.
READ_TIMEOUT_S = 30.0
#: Pending connections the kernel queues before refusing (the socketserver default of 5 resets bursts).
LISTEN_BACKLOG = 1024


class RequestError(Exception):
    """A client error: HTTP status plus a message for the ``detail`` field."""

    def __init__(self, status: HTTPStatus, message: str):
        super().__init__(message)
        self.status = status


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


def _json_value(x: Any) -> Any:
    x = float(x)
    return None if math.isnan(x) else x


def response_rows(
    table: pd.DataFrame | Mapping[str, np.ndarray], weights: list[float], token: str, verbose: bool
) -> list[dict[str, Any]]:
    """The released flat score dicts for scored columns (a DataFrame or column -> (K,) arrays; one per row)."""
    rows = []
    col = {c: np.asarray(table[c], dtype=np.float64).tolist()
           for c in ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "epdms", "sdr")}
    for i, pdms in enumerate(released_pdms(table).tolist()):
        r = {c: v[i] for c, v in col.items()}
        row = {
            "no_at_fault_collisions": _json_value(r["nc"]),
            "drivable_area_compliance": _json_value(r["dac"]),
            "driving_direction_compliance": _json_value(r["ddc"]),
            "traffic_light_compliance": _json_value(r["tlc"]),
            "ego_progress": _json_value(r["ep"]),
            "time_to_collision_within_bound": _json_value(r["ttc"]),
            "lane_keeping": _json_value(r["lk"]),
            "history_comfort": _json_value(r["hc"]),
            "multiplicative_metrics_prod": _json_value(r["nc"] * r["dac"] * r["ddc"] * r["tlc"]),
            "weighted_metrics": [_json_value(r[c]) for c in ("ep", "ttc", "lk", "hc", "ec")],
            "weighted_metrics_array": list(weights),
            "pdm_score": _json_value(r["epdms"]),
            "pdms": _json_value(pdms),
            "pdms_scaled": _json_value(r["sdr"]),
        }
        if verbose:
            row["token"] = token
            row["visual"] = ""
        rows.append(row)
    return rows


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

    Requests are scored concurrently, with no global lock: the scorer's per-scene caches are locked LRUs
    whose racing misses compute the same values, so a slow scene build (PDM-Closed of a scene not in the
    persistent cache) never holds up requests for other scenes. The scorer's kernels hold the GIL, so one
    process uses about one core: :func:`serve` pre-forks ``workers`` processes on one listening socket.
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

    def score(self, body: bytes, group: bool) -> Any:
        from fte_pipeline.scoring.api import ScoringInputError, score_columns

        token, poses, verbose = parse_request(body, group)
        if token not in self.store:
            raise RequestError(HTTPStatus.NOT_FOUND, f"unknown token {token!r} ({len(self.store)} scenes served)")
        try:
            try:  # from memory or the persistent scene cache, without decoding the scene
                table = score_columns(token, poses, config=self.config, cache_dir=self.cache_dir)
            except KeyError:  # not cached (or stale): decode the scene and build its structures
                table = score_columns(self.store.get(token), poses, config=self.config)
        except ScoringInputError as exc:
            raise RequestError(HTTPStatus.UNPROCESSABLE_ENTITY, f"scene {token} cannot be scored: {exc}") from exc
        table["sdr"] = spanning_driving_reward(table, self.variant)
        invalid = np.flatnonzero(~table["valid"])
        if len(invalid):
            i = int(invalid[0])
            raise RequestError(HTTPStatus.UNPROCESSABLE_ENTITY, f"trajectory {i} rejected by the scorer: {table['error'][i]}")
        rows = response_rows(table, self.weights, token, verbose)
        return rows if group else rows[0]


class _Handler(BaseHTTPRequestHandler):
    service: ScoringService  # set on the subclass made by make_server
    protocol_version = "HTTP/1.1"
    timeout = READ_TIMEOUT_S  # socket timeout: a stalled client costs a thread for at most this long

    def setup(self) -> None:
        super().setup()
        # headers and body go out as two writes: without TCP_NODELAY, Nagle + the client's delayed ACK add
        # ~40 ms to every keep-alive response
        self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def _send(self, status: HTTPStatus, payload: Any) -> None:
        body = json.dumps(payload, allow_nan=False).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self) -> None:  # noqa: N802 (http.server naming)
        if self.path.split("?")[0] == "/ping":
            self._send(HTTPStatus.OK, {"status": "ok"})
        elif self.path.split("?")[0] in ("/score", "/score_group"):
            self._send(HTTPStatus.METHOD_NOT_ALLOWED, {"detail": f"{self.path} needs POST"})
        else:
            self._send(HTTPStatus.NOT_FOUND, {"detail": f"no route {self.path}; routes: GET /ping, POST /score, POST /score_group"})

    def do_POST(self) -> None:  # noqa: N802
        route = self.path.split("?")[0]
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            length = -1
        if "Content-Length" not in self.headers and self.headers.get("Transfer-Encoding"):
            self.close_connection = True
            self._send(HTTPStatus.LENGTH_REQUIRED, {"detail": "send the body with a Content-Length header"})
            return
        if length < 0 or length > MAX_BODY_BYTES:  # refused before reading a byte of it
            self.close_connection = True
            self._send(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, {"detail": f"body must be 0..{MAX_BODY_BYTES} bytes"})
            return
        body = self._read_body(length)
        if body is None:
            return
        if route not in ("/score", "/score_group"):
            status = HTTPStatus.METHOD_NOT_ALLOWED if route == "/ping" else HTTPStatus.NOT_FOUND
            self._send(status, {"detail": f"no POST route {self.path}; routes: GET /ping, POST /score, POST /score_group"})
            return
        try:
            self._send(HTTPStatus.OK, self.service.score(body, group=route == "/score_group"))
        except RequestError as exc:
            self._send(exc.status, {"detail": str(exc)})
        except Exception as exc:  # a scorer bug must not kill the server: report it as a 500
            log.exception("scoring failed")
            self._send(HTTPStatus.INTERNAL_SERVER_ERROR, {"detail": f"{type(exc).__name__}: {exc}"})

    def _read_body(self, length: int) -> bytes | None:
        """The body in READ_CHUNK pieces (None, connection closed, if the client stalls or hangs up)."""
        parts, left = [], length
        try:
            while left > 0:
                chunk = self.rfile.read(min(left, READ_CHUNK))
                if not chunk:
                    break
                parts.append(chunk)
                left -= len(chunk)
        except (TimeoutError, OSError):
            left = -1
        if left != 0:
            self.close_connection = True
            if left > 0:
                self._send(HTTPStatus.BAD_REQUEST, {"detail": f"body ended after {length - left} of {length} bytes"})
            return None
        return b"".join(parts)

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (base-class signature)
        log.debug("%s %s", self.address_string(), format % args)


class _Server(ThreadingHTTPServer):
    request_queue_size = LISTEN_BACKLOG
    daemon_threads = True


def make_server(service: ScoringService, host: str = "127.0.0.1", port: int = DEFAULT_PORT) -> ThreadingHTTPServer:
    """A ``ThreadingHTTPServer`` bound to ``host:port`` (port 0 = ephemeral; listen backlog LISTEN_BACKLOG,
    READ_TIMEOUT_S per connection); call ``serve_forever()``."""
    return _Server((host, port), type("ScoringHandler", (_Handler,), {"service": service}))


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def serve(server: ThreadingHTTPServer, workers: int = 1) -> None:
    """Serves until interrupted (SIGINT / SIGTERM): in this process for ``workers`` 1, else in ``workers``
    forked processes that all accept on the server's one listening socket (the kernel spreads connections;
    the socket is non-blocking so a worker that loses the race for a connection goes back to waiting)."""
    if workers <= 1:
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        return
    server.socket.setblocking(False)
    children = []
    for _ in range(workers):
        pid = os.fork()
        if pid == 0:  # worker: serve until the parent terminates it
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            try:
                server.serve_forever()
            finally:
                os._exit(0)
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


def main(argv: list[str] | None = None) -> int:
    """``fte serve-scorer``: serve the scenes of a run (or of --scenes shards) until interrupted."""
    parser = argparse.ArgumentParser(prog="fte serve-scorer", description="HTTP PDM scoring service (Curious-VLA server API)")
    parser.add_argument("--run", default="demo", help="run whose ingest shards hold the scenes (default: demo)")
    parser.add_argument("--runs-root", default="runs", help="folder holding all runs (default: runs)")
    parser.add_argument("--scenes", nargs="+", default=[], help="scene shard files or folders (instead of --run)")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (the released server binds 0.0.0.0)")
    parser.add_argument("--port", type=int, default=int(os.environ.get("REWARD_SERVER_PORT", DEFAULT_PORT)),
                        help="port (default $REWARD_SERVER_PORT or 8901)")
    parser.add_argument("--sdr-variant", choices=sorted(SDR_VARIANTS), default="pdms", help="what pdms_scaled is (default pdms)")
    parser.add_argument("--cache-size", type=int, default=256,
                        help="scenes kept in memory (LRU), decoded and with their scorer structures (~2-5 MB each)")
    parser.add_argument("--scene-cache", default=None,
                        help="persistent scene cache folder (default: the run's score/cache, written by `fte score`)")
    parser.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)),
                        help="server processes pre-forked on the one listening socket (default: the usable cores)")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        shards = scene_shards(Path(args.runs_root) / args.run, args.scenes)
    except (FileNotFoundError, RuntimeError) as exc:
        print(f"fte serve-scorer: {exc}")
        return 2
    store = SceneStore(shards, cache_size=args.cache_size)
    from fte_pipeline.scoring.config import ScorerConfig
    from fte_pipeline.scoring.stage import CACHE_FOLDER

    cache_dir = Path(args.scene_cache) if args.scene_cache else Path(args.runs_root) / args.run / "score" / CACHE_FOLDER
    if not cache_dir.is_dir():
        log.info("no scene cache at %s: scenes are built on their first request (run `fte score` to write it)", cache_dir)
        cache_dir = None
    service = ScoringService(store, args.sdr_variant, ScorerConfig(pdm_cache_size=args.cache_size), cache_dir)
    server = make_server(service, args.host, args.port)
    host, port = server.server_address[:2]
    log.info("serving %d scenes from %d shards on http://%s:%d with %d workers (POST /score, POST /score_group, "
             "GET /ping)", len(store), len(shards), host, port, max(1, args.workers))
    try:
        serve(server, args.workers)
    finally:
        server.server_close()
    return 0
