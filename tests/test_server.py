"""The HTTP scoring service: real uvicorn servers on 127.0.0.1 (ephemeral ports), in a thread or as the
`fte serve-scorer` subprocess with pre-forked workers, and real requests."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from export_fixtures import write_upstream
from fte_pipeline.scene.trajectory_text import navtrain_stats, trajectory_to_text
from fte_pipeline.scene.io import scenes_to_table
from fte_pipeline.scoring.api import score_trajectories
from fte_pipeline.scoring.reward import http_group_scorer, released_pdms, spanning_driving_reward, text_rewards
from fte_pipeline.scoring import server as server_module
from fte_pipeline.scoring.server import (
    SceneStore, ScoringApp, ScoringService, listen_socket, main, response_body, scene_shards, uvicorn_server,
)
from score_stage_fixtures import road_scene, unscoreable_scene
from scoring_fixtures import LANE_WIDTH, straight

A, C = "a" * 16, "c" * 16
RELEASED_KEYS = {
    "no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance", "traffic_light_compliance",
    "ego_progress", "time_to_collision_within_bound", "lane_keeping", "history_comfort", "multiplicative_metrics_prod",
    "weighted_metrics", "weighted_metrics_array", "pdm_score", "pdms", "pdms_scaled",
}


@contextlib.contextmanager
def serving(app: ScoringApp, **server_options):
    """``app`` served by uvicorn in a thread on an ephemeral loopback port; yields the base URL."""
    sock = listen_socket("127.0.0.1", 0)
    server = uvicorn_server(app, **server_options)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.time() + 30
    while not server.started:
        assert thread.is_alive() and time.time() < deadline, "server did not start"
        time.sleep(0.01)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(10)
        sock.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "served"
    write_upstream(run_dir, "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A), unscoreable_scene(C)])})
    store = SceneStore(scene_shards(run_dir), cache_size=1)
    with serving(ScoringApp(ScoringService(store))) as url:
        yield url, run_dir


def _call(url: str, path: str, payload=None, raw: bytes | None = None):
    data = raw if raw is not None else (None if payload is None else json.dumps(payload).encode())
    request = urllib.request.Request(url + path, data=data, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=60) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def test_ping(server):
    assert _call(server[0], "/ping") == (200, {"status": "ok"})


def test_score_matches_api(server):
    url, _ = server
    poses = straight(6.5, lateral=0.3)
    status, row = _call(url, "/score", {"token": A, "poses": poses.tolist(), "verbose": False})
    assert status == 200 and set(row) == RELEASED_KEYS
    direct = score_trajectories(road_scene(A), poses[None])
    assert row["pdms"] == pytest.approx(float(released_pdms(direct)[0]))  # the released raw score, HEAD sub-scores
    assert row["pdms_scaled"] == pytest.approx(float(spanning_driving_reward(direct)[0]))
    assert row["ego_progress"] == pytest.approx(float(direct["ep"][0]))
    assert row["weighted_metrics_array"] == [5.0, 5.0, 2.0, 2.0, 2.0] and len(row["weighted_metrics"]) == 5
    status, verbose = _call(url, "/score", {"token": A, "poses": poses.tolist(), "verbose": True})
    assert verbose["token"] == A and verbose["visual"] == "" and set(verbose) == RELEASED_KEYS | {"token", "visual"}


def test_score_group_equals_single_calls(server):
    url, _ = server
    group = np.stack([straight(6.0), straight(6.0, lateral=LANE_WIDTH), straight(6.0, lateral=-8.0)])
    status, rows = _call(url, "/score_group", {"token": A, "poses": group.tolist()})
    assert status == 200 and len(rows) == 3
    singles = [_call(url, "/score", {"token": A, "poses": p.tolist()})[1] for p in group]
    assert [r["pdms"] for r in rows] == pytest.approx([s["pdms"] for s in singles])
    assert rows[1]["no_at_fault_collisions"] == 0.0 and rows[1]["pdms_scaled"] == 0.0
    assert rows[2]["drivable_area_compliance"] == 0.0


@pytest.mark.parametrize(
    "path, payload, raw, code, needle",
    [
        ("/score", {"token": "f" * 16, "poses": straight(5.0).tolist()}, None, 404, "unknown token"),
        ("/score", {"token": A, "poses": straight(5.0)[:7].tolist()}, None, 400, "8 x 3"),
        ("/score", {"token": A, "poses": [[1, 2]] * 8}, None, 400, "8 x 3"),
        ("/score", {"token": A, "poses": "fast"}, None, 400, "poses"),
        ("/score", None, b'{"token": "' + A.encode() + b'", "poses": [[NaN, 0, 0]' + b', [1, 0, 0]' * 7 + b"]}", 400, "NaN"),
        ("/score", None, b"{not json", 400, "not valid JSON"),
        ("/score", {"poses": straight(5.0).tolist()}, None, 400, "token"),
        ("/score_group", {"token": A, "poses": straight(5.0).tolist()}, None, 400, "B x 8 x 3"),
        ("/score_group", {"token": A, "poses": []}, None, 400, "B x 8 x 3"),
        ("/score", {"token": C, "poses": straight(5.0).tolist()}, None, 422, "cannot be scored"),
        ("/score_group", {"token": A, "poses": [straight(5.0).tolist(), (straight(5.0) * 1e4).tolist()]}, None, 422, "trajectory 1"),
        ("/nope", {"token": A}, None, 404, "routes"),
        ("/ping", {}, None, 405, "routes"),
    ],
)
def test_errors_are_clear_4xx_json(server, path, payload, raw, code, needle):
    status, body = _call(server[0], path, payload, raw)
    assert status == code and needle in body["detail"]


def test_get_on_post_route(server):
    assert _call(server[0], "/score")[0] == 405


def test_text_reward_through_http(server):
    url, _ = server
    stats = navtrain_stats()
    answer = '{"future_trajectory": "' + trajectory_to_text(straight(6.0), stats) + '"}'
    samples = [{"response": answer, "ground_truth": {"token": A}}, {"response": answer, "ground_truth": {"token": "f" * 16}}]
    out = text_rewards(samples, http_group_scorer(url), stats)
    assert out[0]["format"] == 1.0 and out[0]["overall"] > 0.5 and out[1]["overall"] == 0.0


def test_main_without_scenes(tmp_path, capsys):
    assert main(["--run", "missing", "--runs-root", str(tmp_path)]) == 2
    assert "run `fte ingest` first" in capsys.readouterr().out


def test_main_without_uvicorn(tmp_path, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "uvicorn" else real(name, *a))
    assert main(["--run", "missing", "--runs-root", str(tmp_path)]) == 2
    assert "needs uvicorn (the serve extra)" in capsys.readouterr().out


def test_concurrent_requests(server):
    url, _ = server
    results = []

    def hit(i):
        results.append(_call(url, "/score", {"token": A, "poses": straight(5.0 + 0.1 * i).tolist()})[0])

    threads = [threading.Thread(target=hit, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert results == [200] * 8


def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def _raw_exchange(port: int, data: bytes, wait_s: float = 10.0) -> bytes:
    """Sends ``data`` on a fresh connection and reads until the server closes it."""
    with socket.create_connection(("127.0.0.1", port), timeout=wait_s) as sock:
        sock.sendall(data)
        out = b""
        while chunk := sock.recv(65536):
            out += chunk
        return out


def test_chunked_bodies_are_read_and_size_checked_as_they_stream(tmp_path):
    write_upstream(tmp_path / "r", "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A)])})
    with serving(ScoringApp(ScoringService(SceneStore(scene_shards(tmp_path / "r"))), max_body=2000)) as url:
        body = json.dumps({"token": A, "poses": straight(5.0).tolist()}).encode()
        chunked = b"".join(b"%x\r\n%s\r\n" % (len(body[i:i + 100]), body[i:i + 100]) for i in range(0, len(body), 100))
        head = b"POST /score HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n"
        reply = _raw_exchange(_port(url), head + chunked + b"0\r\n\r\n")
        assert reply.startswith(b"HTTP/1.1 200") and b'"pdms_scaled":' in reply
        big = b"".join(b"3e8\r\n" + b" " * 1000 + b"\r\n" for _ in range(3))  # 3000 bytes > max_body 2000
        reply = _raw_exchange(_port(url), head + big)
        assert reply.startswith(b"HTTP/1.1 413") and b"0..2000 bytes" in reply


def test_stalled_body_times_out_and_the_worker_keeps_serving(tmp_path):
    """A client that sends half a body and stalls gets 408 after the read timeout and its connection is
    closed; meanwhile and afterwards the same (single) worker answers other requests."""
    write_upstream(tmp_path / "r", "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A)])})
    with serving(ScoringApp(ScoringService(SceneStore(scene_shards(tmp_path / "r"))), read_timeout_s=1.0)) as url:
        payload = {"token": A, "poses": straight(5.0).tolist()}
        with socket.create_connection(("127.0.0.1", _port(url)), timeout=10) as stalled:
            t0 = time.perf_counter()
            stalled.sendall(b"POST /score HTTP/1.1\r\nHost: x\r\nContent-Length: 1000\r\n\r\n" + b'{"token": ')
            assert _call(url, "/score", payload)[0] == 200  # served while the other body stalls
            reply = b""
            while chunk := stalled.recv(65536):
                reply += chunk
            waited = time.perf_counter() - t0
        assert reply.startswith(b"HTTP/1.1 408") and b"no body bytes for 1 s" in reply
        assert 0.9 < waited < 5.0
        assert _call(url, "/score", payload)[0] == 200



def test_unfinished_headers_time_out_and_the_worker_keeps_serving(tmp_path):
    """A client that connects and never finishes its headers (or sends nothing, or stalls in the headers of
    its second request on a kept-alive connection) gets 408 after the header timeout and is disconnected;
    the same worker answers other requests meanwhile."""
    write_upstream(tmp_path / "r", "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A)])})
    with serving(ScoringApp(ScoringService(SceneStore(scene_shards(tmp_path / "r")))), header_timeout_s=1.0) as url:
        payload = {"token": A, "poses": straight(5.0).tolist()}
        body = json.dumps(payload).encode()
        full = b"POST /score HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n%s" % (len(body), body)
        for first, stall in ((b"", b""), (b"", b"POST /score HTTP/1.1\r\nHost: x\r\nContent-Le"), (full, b"POST /sc")):
            with socket.create_connection(("127.0.0.1", _port(url)), timeout=10) as slow:
                t0 = time.perf_counter()
                slow.sendall(first + stall)
                assert _call(url, "/score", payload)[0] == 200  # served while the other client stalls
                reply = b""
                while chunk := slow.recv(65536):
                    reply += chunk
                waited = time.perf_counter() - t0
            answers = reply.split(b"HTTP/1.1 ")[1:]
            assert len(answers) == (2 if first else 1) and answers[-1].startswith(b"408")
            assert b"request headers not complete after 1 s" in answers[-1]
            assert not first or answers[0].startswith(b"200")
            assert 0.9 < waited < 5.0
        assert _call(url, "/score", payload)[0] == 200



def test_cache_miss_builds_off_the_event_loop(tmp_path, monkeypatch):
    """While a token that is not cached builds its scene (here made to take ~4 s of GIL-holding Python), the
    same single worker keeps answering a cached token; the slow token is answered afterwards, correctly."""
    import fte_pipeline.scoring.api as api

    write_upstream(tmp_path / "r", "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A), road_scene(C)])})
    real_build = api.build_context

    def slow_build(scene, config):
        if scene.token == C:
            deadline = time.perf_counter() + 4.0
            while time.perf_counter() < deadline:  # busy, holds the GIL like decoding and building do
                pass
        return real_build(scene, config)

    monkeypatch.setattr(api, "build_context", slow_build)
    service = ScoringService(SceneStore(scene_shards(tmp_path / "r")))
    with serving(ScoringApp(service)) as url:
        fast = {"token": A, "poses": straight(5.0).tolist()}
        assert _call(url, "/score", fast)[0] == 200  # A is built and cached
        slow_reply = []
        t0 = time.perf_counter()
        slow = threading.Thread(target=lambda: slow_reply.append(_call(url, "/score", {**fast, "token": C})))
        slow.start()
        time.sleep(0.3)  # C's build is under way
        answered = []
        while slow.is_alive() and len(answered) < 3:
            ta = time.perf_counter()
            assert _call(url, "/score", fast)[0] == 200
            answered.append(time.perf_counter() - ta)
        slow.join(30)
        assert len(answered) == 3 and max(answered) < 1.0  # A answered while C built (not after it)
        assert time.perf_counter() - t0 > 4.0
        status, reply = slow_reply[0]
        assert status == 200 and reply == service_score(ScoringService(SceneStore(scene_shards(tmp_path / "r"))), C)


def test_a_cache_miss_parses_its_body_once(tmp_path, monkeypatch):
    """The event loop parses a request body once; a cache miss hands the parsed request to the builder thread."""
    write_upstream(tmp_path / "r", "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A)])})
    parsed = []
    real_parse = server_module.parse_request
    monkeypatch.setattr(server_module, "parse_request", lambda body, group: parsed.append(body) or real_parse(body, group))
    with serving(ScoringApp(ScoringService(SceneStore(scene_shards(tmp_path / "r"))))) as url:
        status, row = _call(url, "/score", {"token": A, "poses": straight(5.0).tolist()})  # first sight: a miss
        assert status == 200 and set(row) == RELEASED_KEYS and len(parsed) == 1
        assert _call(url, "/score_group", {"token": A, "poses": [straight(5.0).tolist()] * 2})[0] == 200
        assert len(parsed) == 2


def test_response_body_is_the_json_of_the_released_dicts():
    """The formatted response equals ``json.dumps`` of the released dicts built one by one (NaN -> null, -0.0,
    tiny and huge floats, verbose keys, a token that needs escaping); an infinite value is refused."""
    rng = np.random.default_rng(5)
    names = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "epdms", "sdr")
    table = {c: rng.choice([0.0, 0.5, 1.0, -0.0, 1e-300, 1.2345e15, np.nan, rng.random()], size=6) for c in names}
    weights = [5.0, 5.0, 2.0, 2.0, 2.0]
    pdms = released_pdms(table)
    value = lambda x: None if np.isnan(x) else float(x)  # noqa: E731
    for token in (A, 'tok"%s\u00e9'):
        for verbose in (False, True):
            rows = []
            for i in range(6):
                r = {c: table[c][i] for c in names}
                row = {"no_at_fault_collisions": value(r["nc"]), "drivable_area_compliance": value(r["dac"]),
                       "driving_direction_compliance": value(r["ddc"]), "traffic_light_compliance": value(r["tlc"]),
                       "ego_progress": value(r["ep"]), "time_to_collision_within_bound": value(r["ttc"]),
                       "lane_keeping": value(r["lk"]), "history_comfort": value(r["hc"]),
                       "multiplicative_metrics_prod": value(r["nc"] * r["dac"] * r["ddc"] * r["tlc"]),
                       "weighted_metrics": [value(r[c]) for c in ("ep", "ttc", "lk", "hc", "ec")],
                       "weighted_metrics_array": weights, "pdm_score": value(r["epdms"]), "pdms": value(pdms[i]),
                       "pdms_scaled": value(r["sdr"])}
                rows.append({**row, "token": token, "visual": ""} if verbose else row)
            for group in (True, False):
                want = json.dumps(rows if group else rows[0], allow_nan=False, separators=(",", ":")).encode()
                assert response_body(table, weights, token, verbose, group) == want
    table["ep"][2] = np.inf
    with pytest.raises(ValueError):
        response_body(table, weights, A, False, True)


def service_score(service: ScoringService, token: str) -> dict:
    """The /score reply for ``token`` computed in-process (the same scene, built without the server)."""
    return json.loads(service.score(json.dumps({"token": token, "poses": straight(5.0).tolist()}).encode(), False))


@pytest.fixture(scope="module")
def prefork(tmp_path_factory):
    """``fte serve-scorer --run`` with 2 pre-forked workers on the score stage's scene cache (subprocess);
    yields (url, server pid)."""
    from fte_pipeline.runner.executor import run_stage
    from score_stage_fixtures import candidates_table

    runs = tmp_path_factory.mktemp("runs")
    run_dir = runs / "served"
    write_upstream(run_dir, "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A)])})
    write_upstream(run_dir, "expand", {"candidates-00000-of-00001.parquet": candidates_table(
        [(A, "straight", "intra", 0.5, 0, straight(6.5, lateral=0.3))])})
    run_stage("score", run_dir, show_progress=False)
    assert any((run_dir / "score" / "cache").glob("*.scene"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "fte_pipeline.cli", "serve-scorer", "--run", "served", "--runs-root",
                             str(runs), "--port", str(port), "--workers", "2", "--log-level", "WARNING"],
                            env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 60
        while True:
            try:
                if _call(url, "/ping")[0] == 200:
                    break
            except OSError:
                assert proc.poll() is None and time.time() < deadline, "server did not come up"
                time.sleep(0.1)
        yield url, proc.pid
    finally:
        proc.terminate()
        assert proc.wait(timeout=20) in (0, -15)


def test_prefork_server_from_the_scene_cache_under_concurrency(prefork):
    """8 concurrent clients x 6 requests, each on a new connection, against 2 pre-forked workers: all
    answered 200 with the API's scores; never a refused or reset connection."""
    url, _ = prefork
    outcomes: list = []

    def client(i: int) -> None:
        for j in range(6):
            poses = [straight(5.0 + 0.1 * i, lateral=0.05 * j).tolist()] * 8
            try:
                outcomes.append(_call(url, "/score_group", {"token": A, "poses": poses}))
            except OSError as exc:  # refused / reset
                outcomes.append((type(exc).__name__, None))

    threads = [threading.Thread(target=client, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert [code for code, _ in outcomes] == [200] * 48
    expected = score_trajectories(road_scene(A), np.stack([straight(5.0)] * 8))
    first = next(body for code, body in outcomes if body[0]["ego_progress"] == float(expected["ep"][0]))
    assert first[0]["pdm_score"] == float(expected["epdms"][0])


def _released_reward(url: str, token: str, poses: list, attempts: list) -> dict[str, float]:
    """The released EasyR1 reward client for one sample (curious-vla-formats.md §5.1): POST
    ``{"token", "poses" (8 x 3), "verbose": false}`` to ``/score`` on a new connection, 3 tries, 120 s
    timeout; ``{"overall": pdms_scaled, "format": 1.0, "accuracy": pdms_scaled, "pdms": pdms}``."""
    body = json.dumps({"token": token, "poses": poses, "verbose": False}).encode()
    for _ in range(3):
        attempts.append(token)
        try:
            request = urllib.request.Request(url + "/score", data=body, headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(request, timeout=120) as response:
                row = json.loads(response.read())
            return {"overall": row["pdms_scaled"], "format": 1.0, "accuracy": row["pdms_scaled"], "pdms": row["pdms"]}
        except OSError:
            continue
    return {"overall": 0.0, "format": 0.0, "accuracy": 0.0, "pdms": 0.0}


def test_released_easyr1_client_against_prefork_server(prefork):
    """The released reward client's traffic: a 96-thread pool, one /score request per sample on a new
    connection, 192 samples (plus its /score_group form for a group of 8): every sample scored on its first
    try, with the scorer's released pdms / SDR."""
    url, _ = prefork
    rng = np.random.default_rng(0)
    samples = [(straight(4.0 + 4.0 * rng.random(), lateral=0.5 * rng.standard_normal())).tolist() for _ in range(192)]
    attempts: list = []
    with ThreadPoolExecutor(96) as pool:
        rewards = list(pool.map(lambda poses: _released_reward(url, A, poses, attempts), samples))
    assert len(attempts) == len(samples)  # no retry was needed
    direct = score_trajectories(road_scene(A), np.asarray(samples))  # one batch: equal to 1e-12, not bitwise
    assert [r["overall"] for r in rewards] == pytest.approx(spanning_driving_reward(direct).tolist(), rel=1e-12, abs=1e-12)
    assert [r["pdms"] for r in rewards] == pytest.approx(released_pdms(direct).tolist(), rel=1e-12, abs=1e-12)
    assert all(r["format"] == 1.0 and r["accuracy"] == r["overall"] for r in rewards)
    status, rows = _call(url, "/score_group", {"token": A, "poses": samples[:8], "verbose": False})
    assert status == 200 and [r["pdms_scaled"] for r in rows] == pytest.approx([r["overall"] for r in rewards[:8]], rel=1e-12)
    assert set(rows[0]) == RELEASED_KEYS


def _worker_peak_rss_mb(pid: int) -> dict[int, float]:
    """VmHWM (peak resident set, MB) of each worker process of the server ``pid``."""
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    out = {}
    for child in map(int, children):
        for line in Path(f"/proc/{child}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                out[child] = int(line.split()[1]) / 1024
    return out


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads worker memory from Linux /proc")
def test_50mb_bodies_are_refused_early_with_bounded_memory(prefork):
    """50 MB bodies, declared (Content-Length) or chunked, sent in full by the client: refused with 413
    (from the header, or once 4 MB have streamed in), and no worker's peak RSS grows by 64 MB."""
    from fte_pipeline.scoring.server import MAX_BODY_BYTES

    url, pid = prefork
    before = _worker_peak_rss_mb(pid)
    chunk = b" " * (1024 * 1024)
    for head, piece in (
        (b"POST /score HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n" % (50 * len(chunk)), chunk),
        (b"POST /score_group HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n", b"100000\r\n" + chunk + b"\r\n"),
    ):
        for _ in range(2):  # each worker likely gets one of the two
            with socket.create_connection(("127.0.0.1", _port(url)), timeout=30) as sock:
                sock.sendall(head)
                try:
                    for _ in range(50):
                        sock.sendall(piece)
                except (BrokenPipeError, ConnectionResetError):  # refused: the server closed the connection
                    pass
                reply = b""
                try:
                    while data := sock.recv(65536):
                        reply += data
                except ConnectionResetError:
                    pass
            assert reply.startswith(b"HTTP/1.1 413") and str(MAX_BODY_BYTES).encode() in reply
    after = _worker_peak_rss_mb(pid)
    assert after.keys() == before.keys() and len(after) == 2
    assert max(after[w] - before[w] for w in after) < 64
    assert _call(url, "/ping")[0] == 200



def test_warm_up_loads_the_cached_scenes_that_fit_the_memory_budget(tmp_path, monkeypatch):
    """``scenes_in_budget`` counts scenes at the mean cache-entry size (BUILT_SCENE_MB without a cache);
    ``warm_up`` loads the cached ones into memory (here A; B has no entry), so requests for them read neither
    the cache nor a scene shard."""
    from fte_pipeline.scoring import api, scene_cache
    from fte_pipeline.scoring.server import BUILT_SCENE_MB, scenes_in_budget

    B = "b" * 16
    config = api.ScorerConfig()
    path = scene_cache.save(tmp_path / "cache", *api.scene_entry(road_scene(A), config), config)
    entry_mb = path.stat().st_size / 2**20
    assert scenes_in_budget(2.5 * entry_mb, tmp_path / "cache") == 2
    assert scenes_in_budget(0.1 * entry_mb, tmp_path / "cache") == 1
    assert scenes_in_budget(10 * BUILT_SCENE_MB, None) == 10
    api.forget_scenes([A, B])  # as in a fresh process (other tests score these tokens too)
    write_upstream(tmp_path / "r", "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A), road_scene(B)])})
    store = SceneStore(scene_shards(tmp_path / "r"))
    service = ScoringService(store, scorer_config=config, cache_dir=tmp_path / "cache")
    assert service.warm_up() == 1
    path.unlink()  # A is now served from the warmed-up memory alone
    monkeypatch.setattr(store, "get", lambda token: pytest.fail(f"decoded scene {token} despite the warm-up"))
    row = json.loads(service.score(json.dumps({"token": A, "poses": straight(6.0).tolist()}).encode(), group=False))
    assert row["ego_progress"] == float(score_trajectories(road_scene(A), straight(6.0)[None], config=config)["ep"][0])
