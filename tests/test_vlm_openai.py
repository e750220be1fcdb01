"""The openai backend end to end against a loopback OpenAI-compatible server that serves the tiny
Qwen2.5-VL model's generations (data-URL images, concurrency, retries on 500, fail-fast on 400, cache)."""

from __future__ import annotations

import base64
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

import pytest
from test_vlm_transformers import image_bytes, sample_requests

from fte_pipeline.vlm.base import VLMBackend, VLMRequest, get_backend


def request_from_messages(body: dict) -> VLMRequest:
    """Rebuilds the VLMRequest a chat-completions body encodes; images must be base64 data URLs."""
    messages = body["messages"]
    system = messages[0]["content"] if messages and messages[0]["role"] == "system" else None
    turns = messages[1:] if system is not None else messages
    few_shot = [(turns[i]["content"][0]["text"], turns[i + 1]["content"][0]["text"]) for i in range(0, len(turns) - 1, 2)]
    images, prompt = [], ""
    for part in turns[-1]["content"]:
        if part["type"] == "image_url":
            url = part["image_url"]["url"]
            head, _, data = url.partition(",")
            assert head in ("data:image/jpeg;base64", "data:image/png;base64"), head
            images.append(base64.b64decode(data))
        else:
            prompt = part["text"]
    return VLMRequest(
        prompt, images, system=system, max_tokens=body["max_completion_tokens"], temperature=body["temperature"],
        few_shot=few_shot or None, seed=body.get("seed"),
    )


class _JoiningHTTPServer(ThreadingHTTPServer):
    """ThreadingHTTPServer whose ``server_close()`` waits for the request threads still running (the stdlib's are
    daemon threads, never joined: one still inside the tiny model's generation after its client timed out was
    torn down at interpreter exit, and the whole pytest process aborted with "terminate called without an active
    exception", rc 134, after every test had passed)."""

    daemon_threads = False


class LoopbackServer:
    """A chat-completions server on 127.0.0.1:<ephemeral>; ``answer(request, body) -> text`` makes replies.

    ``fail_first`` requests get HTTP 500 (then normal service); every received body is kept in ``bodies``.
    """

    def __init__(self, answer: Callable[[VLMRequest, dict], str], fail_first: int = 0, status: int = 500, delay_s: float = 0.0):
        self.answer, self.fail_first, self.status, self.delay_s = answer, fail_first, status, delay_s
        self.bodies: list[dict] = []
        self.in_flight = self.max_in_flight = 0
        self.lock = threading.Lock()
        self.model_lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with server.lock:
                    server.bodies.append(body)
                    fail = len(server.bodies) <= server.fail_first
                    server.in_flight += 1
                    server.max_in_flight = max(server.max_in_flight, server.in_flight)
                try:
                    time.sleep(server.delay_s)
                    if fail or self.path != "/v1/chat/completions":
                        self._send(server.status if fail else 404, {"error": {"message": "injected failure", "type": "server_error"}})
                        return
                    with server.model_lock:
                        text = server.answer(request_from_messages(body), body)
                    self._send(200, {
                        "id": f"chatcmpl-{len(server.bodies)}", "object": "chat.completion", "created": 0, "model": body["model"],
                        "choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": text}}],
                        "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
                    })
                finally:
                    with server.lock:
                        server.in_flight -= 1

            def _send(self, code: int, payload: dict) -> None:
                data = json.dumps(payload).encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = _JoiningHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self) -> "LoopbackServer":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def model_server(backend: VLMBackend, **kwargs) -> LoopbackServer:
    """A loopback server answering with ``backend``'s generation for the rebuilt request."""
    return LoopbackServer(lambda req, _body: backend.generate([req])[0].text, **kwargs)


def test_end_to_end_serves_the_tiny_model_with_data_url_images(tiny_backend, tmp_path):
    requests = sample_requests()
    with model_server(tiny_backend) as server:
        backend = get_backend("openai", model="tiny-qwen", base_url=server.base_url, cache_dir=tmp_path / "cache", concurrency=4)
        out = backend.generate(requests)
    assert [r.error for r in out] == [None, None, None]
    assert [r.text for r in out] == [r.text for r in tiny_backend.generate(requests)]
    received = {request_from_messages(b).prompt: request_from_messages(b) for b in server.bodies}
    for req in requests:
        got = received[req.prompt]
        assert got.images == req.images and got.system == req.system and got.few_shot == req.few_shot
    image_parts = [p for b in server.bodies for p in b["messages"][-1]["content"] if p["type"] == "image_url"]
    assert sorted(p["image_url"]["url"][:22] for p in image_parts) == ["data:image/jpeg;base64", "data:image/png;base64,"]


def test_cache_makes_a_rerun_send_nothing(tiny_backend, tmp_path):
    with model_server(tiny_backend) as server:
        first = get_backend("openai", model="tiny-qwen", base_url=server.base_url, cache_dir=tmp_path / "c").generate(sample_requests())
        sent = len(server.bodies)
        rerun = get_backend("openai", model="tiny-qwen", base_url=server.base_url, cache_dir=tmp_path / "c")
        again = rerun.generate(sample_requests())
        assert len(server.bodies) == sent == 3 and rerun.num_sent == 0
        assert all(r.cached for r in again) and [r.text for r in again] == [r.text for r in first]
        other_model = get_backend("openai", model="another", base_url=server.base_url, cache_dir=tmp_path / "c")
        other_model.generate(sample_requests()[:1])
        assert len(server.bodies) == 4  # the model is part of the key


def test_retries_with_backoff_on_500(tiny_backend):
    with model_server(tiny_backend, fail_first=2) as server:
        backend = get_backend("openai", model="tiny-qwen", base_url=server.base_url, max_retries=3, backoff_s=0.01)
        out = backend.generate(sample_requests()[:1])
    assert out[0].ok and len(server.bodies) == 3 and backend.num_sent == 3
    with model_server(tiny_backend, fail_first=10) as server:
        backend = get_backend("openai", model="tiny-qwen", base_url=server.base_url, max_retries=2, backoff_s=0.01)
        out = backend.generate(sample_requests()[:1])
    assert not out[0].ok and "gave up after 3 attempts" in out[0].error and "HTTP 500" in out[0].error


def test_client_errors_fail_fast_and_dead_servers_time_out(tiny_backend):
    with model_server(tiny_backend, fail_first=10, status=400) as server:
        backend = get_backend("openai", model="tiny-qwen", base_url=server.base_url, max_retries=3, backoff_s=0.01)
        out = backend.generate(sample_requests()[:1])
    assert "HTTP 400" in out[0].error and len(server.bodies) == 1
    with model_server(tiny_backend, delay_s=1.0) as server:
        backend = get_backend("openai", model="tiny-qwen", base_url=server.base_url, timeout_s=0.2, max_retries=1, backoff_s=0.01)
        out = backend.generate(sample_requests()[:1])
    assert "APITimeoutError" in out[0].error and backend.num_sent == 2


def test_concurrency_limit_keeps_several_but_bounded_requests_in_flight():
    echo = LoopbackServer(lambda req, _b: f"echo {req.prompt}", delay_s=0.15)
    requests = [VLMRequest(f"q{i}", [image_bytes((i, i, i))]) for i in range(8)]
    with echo:
        out = get_backend("openai", model="m", base_url=echo.base_url, concurrency=3).generate(requests)
    assert [r.text for r in out] == [f"echo q{i}" for i in range(8)]
    assert echo.max_in_flight == 3


def test_client_side_pixel_bound_and_bad_images():
    echo = LoopbackServer(lambda req, _b: "ok")
    big = image_bytes((10, 20, 30), (640, 480))
    with echo:
        backend = get_backend("openai", model="m", base_url=echo.base_url, max_pixels=64 * 48)
        out = backend.generate([VLMRequest("x", [big]), VLMRequest("y", [b"GIF89a..."], key="tok")])
    from PIL import Image
    import io

    sent = request_from_messages(echo.bodies[0]).images[0]
    assert out[0].ok and Image.open(io.BytesIO(sent)).size == (64, 48)
    assert not out[1].ok and "tok" in out[1].error and len(echo.bodies) == 1


def test_backend_validates_its_options():
    with pytest.raises(ValueError, match="model"):
        get_backend("openai", model="")
    with pytest.raises(ValueError, match="concurrency"):
        get_backend("openai", model="m", concurrency=0)


def test_shared_backend_reuses_per_option_set_and_closes_the_evicted(monkeypatch):
    """One backend per (name, options) per process; the least recently used beyond SHARED_BACKENDS is closed."""
    from fte_pipeline.vlm import base as vlm_base

    built: list[tuple[str, dict]] = []
    closed: list[dict] = []

    class Recorder(VLMBackend):
        def __init__(self, options: dict):
            self.options = options

        @property
        def model(self) -> str:
            return str(self.options["model"])

        def generate(self, requests):
            return []

        def close(self) -> None:
            closed.append(self.options)

    def fake_get_backend(name, **options):
        built.append((name, options))
        return Recorder(options)

    monkeypatch.setattr(vlm_base, "get_backend", fake_get_backend)
    monkeypatch.setattr(vlm_base, "_shared", type(vlm_base._shared)())
    a = vlm_base.shared_backend("openai", {"model": "a", "base_url": "http://x/v1"})
    assert vlm_base.shared_backend("openai", {"base_url": "http://x/v1", "model": "a"}) is a  # key order does not matter
    b = vlm_base.shared_backend("openai", {"model": "b"})
    assert vlm_base.shared_backend("openai", {"model": "a", "base_url": "http://x/v1"}) is a  # a is now the most recent
    assert len(built) == 2 and closed == []
    vlm_base.shared_backend("openai", {"model": "c"})  # evicts b, the least recently used
    assert closed == [{"model": "b"}]
    assert vlm_base.shared_backend("openai", {"model": "a", "base_url": "http://x/v1"}) is a
    assert vlm_base.shared_backend("openai", {"model": "b"}) is not b and len(built) == 4
