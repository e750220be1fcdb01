"""The HTTP scoring service: a real server on 127.0.0.1 (ephemeral port) in a thread, real requests."""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request

import numpy as np
import pytest

from export_fixtures import write_upstream
from fte_pipeline.scene.trajectory_text import navtrain_stats, trajectory_to_text
from fte_pipeline.scene.io import scenes_to_table
from fte_pipeline.scoring.api import score_trajectories
from fte_pipeline.scoring.reward import http_group_scorer, released_pdms, spanning_driving_reward, text_rewards
from fte_pipeline.scoring.server import SceneStore, ScoringService, main, make_server, scene_shards
from score_stage_fixtures import road_scene, unscoreable_scene
from scoring_fixtures import LANE_WIDTH, straight

A, C = "a" * 16, "c" * 16
RELEASED_KEYS = {
    "no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance", "traffic_light_compliance",
    "ego_progress", "time_to_collision_within_bound", "lane_keeping", "history_comfort", "multiplicative_metrics_prod",
    "weighted_metrics", "weighted_metrics_array", "pdm_score", "pdms", "pdms_scaled",
}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "served"
    write_upstream(run_dir, "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A), unscoreable_scene(C)])})
    store = SceneStore(scene_shards(run_dir), cache_size=1)
    httpd = make_server(ScoringService(store), "127.0.0.1", 0)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}", run_dir
    httpd.shutdown()
    httpd.server_close()
    thread.join(5)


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


def _raw_exchange(port: int, head: bytes, body: bytes = b"", wait_s: float = 10.0) -> bytes:
    import socket

    with socket.create_connection(("127.0.0.1", port), timeout=wait_s) as sock:
        sock.sendall(head + body)
        out = b""
        while chunk := sock.recv(65536):
            out += chunk
        return out


def test_oversized_body_is_refused_before_it_is_read(server):
    from fte_pipeline.scoring import server as srv

    port = int(server[0].rsplit(":", 1)[1])
    head = f"POST /score HTTP/1.1\r\nHost: x\r\nContent-Length: {50 * 1024 * 1024}\r\n\r\n".encode()
    reply = _raw_exchange(port, head)  # headers only: the server must answer without waiting for 50 MB
    assert reply.startswith(b"HTTP/1.1 413") and str(srv.MAX_BODY_BYTES).encode() in reply


def test_stalled_body_is_dropped_after_the_read_timeout(tmp_path, monkeypatch):
    import time

    from fte_pipeline.scoring import server as srv

    monkeypatch.setattr(srv._Handler, "timeout", 0.5)
    write_upstream(tmp_path / "r", "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A)])})
    httpd = make_server(ScoringService(SceneStore(scene_shards(tmp_path / "r"))), "127.0.0.1", 0)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        head = b"POST /score HTTP/1.1\r\nHost: x\r\nContent-Length: 1000\r\n\r\n"
        t0 = time.perf_counter()
        reply = _raw_exchange(httpd.server_address[1], head, b'{"token": ')  # 10 of 1000 bytes, then silence
        assert time.perf_counter() - t0 < 5.0 and b"200 OK" not in reply
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(5)


def test_prefork_server_from_the_scene_cache_under_concurrency(tmp_path):
    """``fte serve-scorer --run`` with 2 pre-forked workers on the score stage's scene cache: 8 concurrent
    clients, each opening a new connection per request, all answered 200 with the API's scores; never a
    refused or reset connection."""
    import os
    import socket
    import subprocess
    import sys
    import time

    from fte_pipeline.runner.executor import run_stage
    from score_stage_fixtures import candidates_table

    run_dir = tmp_path / "runs" / "served"
    write_upstream(run_dir, "ingest", {"scenes-00000-of-00001.parquet": scenes_to_table([road_scene(A)])})
    write_upstream(run_dir, "expand", {"candidates-00000-of-00001.parquet": candidates_table(
        [(A, "straight", "intra", 0.5, 0, straight(6.5, lateral=0.3))])})
    run_stage("score", run_dir, show_progress=False)
    assert any((run_dir / "score" / "cache").glob("*.scene"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "fte_pipeline.cli", "serve-scorer", "--run", "served", "--runs-root",
                             str(tmp_path / "runs"), "--port", str(port), "--workers", "2", "--log-level", "WARNING"],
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
    finally:
        proc.terminate()
        assert proc.wait(timeout=20) == 0 or proc.returncode == -15
