"""Reward-server throughput: ``fte serve-scorer`` on loopback under 8 concurrent clients.

Scenes: ``--run NAME`` (``<runs-root>/NAME/ingest``), ``--scenes PATH ...``, or by default the bundled sample
ingested into a temporary run. The server is started as a subprocess on an ephemeral loopback port
(``--server-cores`` pins it, default: every allowed core), then:

1. ``first_request_s``: wall time of the first ``POST /score`` after ``GET /ping`` answers (a fresh server,
   nothing cached: scene decode, per-scene structures, PDM-Closed and human baselines, scoring);
2. hot: ``--clients`` threads (default 8), each with its own keep-alive connection (a plain socket), send ``POST /score_group``
   (G = 8 candidates: the logged GT and 7 perturbations from bench_scorer) for ``--seconds`` on
   ``--hot-tokens`` tokens (default 4), after one warm-up request per token;
3. random: the same for ``--seconds`` on uniformly random tokens of all served scenes.

``--scene-cache DIR`` serves from a persistent scene cache (:mod:`fte_pipeline.scoring.scene_cache`; the
score stage writes ``runs/<run>/score/cache``, the default with ``--run`` when it exists): entries missing
there are written first, the way the score stage writes them, and the server starts with ``--scene-cache DIR``,
so ``first_request_s`` and the random phase measure a fresh server on a warm cache. ``--workers`` is passed to
the server (default: its cores).

Every request is bounded (``--timeout`` s); a refused / reset connection or a non-200 answer counts as an
error (reported, and the connection is reopened). Each phase also prints the server's CPU time per request
(user + system of the server and its workers, from /proc), a figure that depends less on other load on the
machine than the request rate does. Loopback only, bounded in clients and time.
The LAST line is ``hot_requests_per_s=<float> random_requests_per_s=<float> p99_ms=<float> first_request_s=<float>``
(p99 over the random phase; the per-phase p50 / p99 are printed above it).
"""

from __future__ import annotations

import argparse
import atexit
import http.client
import json
import os
import random
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_scorer import perturbed_candidates, scene_shard_paths  # noqa: E402

from fte_pipeline.scene.io import read_scenes  # noqa: E402


def _fill_cache(folder: Path, shards: list[Path]) -> int:
    """Writes the scene-cache entries of ``shards``' scenes that ``folder`` lacks (as the score stage does)."""
    from fte_pipeline.scoring import scene_cache
    from fte_pipeline.scoring.api import ScorerConfig, ScoringInputError, scene_entry

    config, written = ScorerConfig(), 0
    for path in shards:
        for scene in read_scenes(path):
            if not scene_cache.is_current(folder, scene.token, config):
                try:
                    scene_cache.save(folder, *scene_entry(scene, config), config)
                except ScoringInputError:
                    continue
                written += 1
    return written


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) used so far by process ``pid`` and its child processes (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK") + sum(_cpu_s(int(c)) for c in children)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Client:
    """One keep-alive loopback HTTP/1.1 connection on a plain socket (``http.client`` costs the benchmark
    process ~0.2 ms of CPU per request, taken from the 2 cores the server runs on); ``post`` returns
    (ok, seconds, why)."""

    def __init__(self, port: int, timeout: float):
        self.port, self.timeout = port, timeout
        self.sock: socket.socket | None = None

    def post(self, path: str, body: bytes) -> tuple[bool, float, str]:
        request = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                   f"Content-Length: {len(body)}\r\n\r\n").encode() + body
        t0 = time.perf_counter()
        try:
            if self.sock is None:
                self.sock = socket.create_connection(("127.0.0.1", self.port), timeout=self.timeout)
                self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.sock.sendall(request)
            status, close = self._response()
            ok, why = status == 200, f"HTTP {status}"
            if close:
                self._close()
        except (OSError, ValueError) as exc:  # refused / reset / timed out / malformed answer
            self._close()
            ok, why = False, type(exc).__name__
        return ok, time.perf_counter() - t0, why

    def _response(self) -> tuple[int, bool]:
        """Reads one response; returns (status, whether the server closes the connection)."""
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionResetError("connection closed before the response headers")
            data += chunk
        head, body = data.split(b"\r\n\r\n", 1)
        lines = head.decode("latin-1").split("\r\n")
        headers = dict(line.lower().split(": ", 1) for line in lines[1:])
        length = int(headers["content-length"])
        while len(body) < length:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionResetError("connection closed inside the response body")
            body += chunk
        return int(lines[0].split()[1]), headers.get("connection") == "close"

    def _close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        self.sock = None


def _phase(port: int, bodies: dict[str, bytes], tokens: list[str], clients: int, seconds: float, timeout: float, seed: int):
    """Runs ``clients`` threads for ``seconds``; returns (requests/s, latencies s, errors by kind)."""
    lat: list[list[float]] = [[] for _ in range(clients)]
    errors: list[dict[str, int]] = [{} for _ in range(clients)]
    stop = time.perf_counter() + seconds

    def work(i: int) -> None:
        rng, client = random.Random(seed * 1000 + i), _Client(port, timeout)
        while time.perf_counter() < stop:
            ok, dt, why = client.post("/score_group", bodies[rng.choice(tokens)])
            if ok:
                lat[i].append(dt)
            else:
                errors[i][why] = errors[i].get(why, 0) + 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=work, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    merged: dict[str, int] = {}
    for e in errors:
        for k, v in e.items():
            merged[k] = merged.get(k, 0) + v
    flat = [x for part in lat for x in part]
    return len(flat) / wall, np.asarray(flat), merged


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run")
    parser.add_argument("--runs-root", default="runs")
    parser.add_argument("--scenes", nargs="+")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=10.0, help="duration of each phase")
    parser.add_argument("--hot-tokens", type=int, default=4)
    parser.add_argument("--timeout", type=float, default=30.0, help="per-request bound, s")
    parser.add_argument("--server-cores", help="comma-separated cores for the server (default: all allowed)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scene-cache", help="persistent scene cache folder (filled first where entries are missing)")
    parser.add_argument("--workers", type=int, help="server worker processes (default: the server's cores)")
    args = parser.parse_args(argv)
    if not 1 <= args.clients <= 64 or not 0 < args.seconds <= 120:
        sys.exit("bench_server: --clients must be 1..64 and --seconds 0..120")

    shards = scene_shard_paths(args, "bench_server")
    bodies: dict[str, bytes] = {}
    single: dict[str, bytes] = {}
    for path in shards:
        for scene in read_scenes(path):
            cands = perturbed_candidates(scene, 8, args.seed)
            bodies[scene.token] = json.dumps({"token": scene.token, "poses": cands.tolist()}).encode()
            single[scene.token] = json.dumps({"token": scene.token, "poses": cands[0].tolist()}).encode()
    tokens = sorted(bodies)
    port = _free_port()
    cmd = [sys.executable, "-m", "fte_pipeline.cli", "serve-scorer", "--port", str(port), "--log-level", "WARNING",
           "--scenes", *map(str, shards)]
    cache_dir = args.scene_cache or (args.run and Path(args.runs_root) / args.run / "score" / "cache")
    if cache_dir and (args.scene_cache or Path(cache_dir).is_dir()):
        print(f"bench_server: scene cache {cache_dir}: {_fill_cache(Path(cache_dir), shards)} entries written")
        cmd += ["--scene-cache", str(cache_dir)]
    workers = args.workers or (len(args.server_cores.split(",")) if args.server_cores else len(os.sched_getaffinity(0)))
    cmd += ["--workers", str(workers)]
    env = dict(os.environ)
    if args.server_cores:
        cmd = ["taskset", "-c", args.server_cores, *cmd]
    t_start = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env)
    atexit.register(proc.kill)
    deadline = time.time() + 300
    while True:
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
            conn.request("GET", "/ping")
            if conn.getresponse().status == 200:
                break
        except OSError:
            pass
        if proc.poll() is not None or time.time() > deadline:
            sys.exit("bench_server: the server did not come up")
        time.sleep(0.05)
    ready_s = time.perf_counter() - t_start
    ok, first_s, why = _Client(port, 300.0).post("/score", single[tokens[0]])
    if not ok:
        sys.exit(f"bench_server: first request failed: {why}")
    print(f"bench_server: {len(tokens)} scenes, {args.clients} clients, {workers} workers, G=8, {args.seconds:g} s per phase; "
          f"server ready after {ready_s:.2f} s, first /score {first_s:.3f} s")
    hot = tokens[: args.hot_tokens]
    warm = _Client(port, args.timeout)
    for t in hot:
        warm.post("/score_group", bodies[t])
    results = {}
    for name, pool in (("hot", hot), ("random", tokens)):
        cpu0 = _cpu_s(proc.pid)
        rate, lat, errors = _phase(port, bodies, pool, args.clients, args.seconds, args.timeout, args.seed)
        cpu_ms = 1e3 * (_cpu_s(proc.pid) - cpu0) / max(len(lat), 1)
        p50, p99 = (1e3 * np.percentile(lat, q) if len(lat) else float("nan") for q in (50, 99))
        print(f"{name}: {rate:.1f} requests/s ({len(lat)} ok), p50 {p50:.1f} ms, p99 {p99:.1f} ms, "
              f"server CPU {cpu_ms:.2f} ms/request, errors {errors or 'none'}")
        results[name] = (rate, p99)
    proc.terminate()
    proc.wait(timeout=10)
    print(f"hot_requests_per_s={results['hot'][0]:.1f} random_requests_per_s={results['random'][0]:.1f} "
          f"p99_ms={results['random'][1]:.1f} first_request_s={first_s:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
