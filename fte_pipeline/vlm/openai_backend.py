"""Backend for any OpenAI-compatible chat-completions server (vLLM serving Qwen2.5-VL in production).

Images travel as base64 data URLs in ``image_url`` parts (no ``<image>`` placeholder in the text).
Up to ``concurrency`` requests are in flight at once (``AsyncOpenAI`` + a semaphore) so the server can
batch continuously; each request is retried with exponential backoff on timeouts, connection errors,
HTTP 429 and 5xx, and fails fast on other 4xx. Successful answers go to an on-disk
:class:`~fte_pipeline.vlm.cache.ResponseCache` keyed by (model, prompt, sampling, image hashes), so a
rerun sends no request for anything already answered.
"""

from __future__ import annotations

import asyncio
import os
import threading
from pathlib import Path
from typing import Any

from fte_pipeline.vlm.base import VLMBackend, VLMRequest, VLMResponse, chat_messages
from fte_pipeline.vlm.cache import ResponseCache
from fte_pipeline.vlm.images import bound_pixels, to_data_url


class OpenAIBackend(VLMBackend):
    """Chat completions against ``base_url`` with bounded concurrency, retries, timeouts and a disk cache.

    Args:
        model: the served model name (e.g. "Qwen/Qwen2.5-VL-72B-Instruct").
        base_url: the server's API root, e.g. "http://127.0.0.1:8000/v1".
        api_key_env: environment variable holding the API key; "EMPTY" is sent when it is unset (vLLM default).
        concurrency: maximum requests in flight.
        timeout_s: per-attempt timeout, seconds.
        max_retries: retries after the first attempt for retryable errors.
        backoff_s: first retry delay, seconds; doubles each retry (capped at 30 s).
        cache_dir: folder of the response cache; None disables caching.
        max_pixels: downscale images client-side to at most this many pixels before encoding (None: as is).
        extra_body: extra JSON fields for the server (e.g. vLLM's ``{"top_k": 1}``).
    """

    name = "openai"

    def __init__(
        self,
        model: str,
        base_url: str = "http://127.0.0.1:8000/v1",
        api_key_env: str = "OPENAI_API_KEY",
        concurrency: int = 32,
        timeout_s: float = 120.0,
        max_retries: int = 3,
        backoff_s: float = 1.0,
        cache_dir: str | Path | None = None,
        max_pixels: int | None = None,
        extra_body: dict[str, Any] | None = None,
    ):
        if not model:
            raise ValueError("openai backend: `model` (the served model name) is required")
        if concurrency < 1:
            raise ValueError(f"openai backend: concurrency must be >= 1, got {concurrency}")
        self._model = model
        self.base_url = base_url
        self.api_key = os.environ.get(api_key_env) or "EMPTY"
        self.concurrency = concurrency
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.cache = ResponseCache(cache_dir) if cache_dir else None
        self.max_pixels = max_pixels
        self.extra_body = dict(extra_body or {})
        #: requests actually sent to the server by this backend (attempts, retries included).
        self.num_sent = 0

    @property
    def model(self) -> str:
        return self._model

    def generate(self, requests: list[VLMRequest]) -> list[VLMResponse]:
        results: list[VLMResponse | None] = [None] * len(requests)
        keys = [req.cache_key(self._model) for req in requests]
        pending = []
        for i, (req, key) in enumerate(zip(requests, keys)):
            text = self.cache.get(key) if self.cache is not None else None
            if text is not None:
                results[i] = VLMResponse(text=text, cached=True, model=self._model)
            else:
                pending.append(i)
        if pending:
            answers = _run_coroutine(self._generate_async([requests[i] for i in pending]))
            for i, response in zip(pending, answers):
                results[i] = response
                if self.cache is not None and response.ok:
                    self.cache.put(keys[i], response.text, self._model)
        return [r for r in results if r is not None]

    async def _generate_async(self, requests: list[VLMRequest]) -> list[VLMResponse]:
        from openai import AsyncOpenAI

        client = AsyncOpenAI(base_url=self.base_url, api_key=self.api_key, timeout=self.timeout_s, max_retries=0)
        semaphore = asyncio.Semaphore(self.concurrency)
        try:
            return list(await asyncio.gather(*(self._one(client, semaphore, req) for req in requests)))
        finally:
            await client.close()

    async def _one(self, client, semaphore: asyncio.Semaphore, req: VLMRequest) -> VLMResponse:
        import openai

        who = f"request {req.key or '?'} to {self.base_url}"
        try:
            messages = chat_messages(req, self._image_part)
        except (ValueError, OSError) as exc:
            return VLMResponse(text="", error=f"{who}: bad image: {exc}", model=self._model)
        body: dict[str, Any] = {
            "model": self._model,
            "messages": messages,
            "max_completion_tokens": req.max_tokens,
            "temperature": req.temperature,
        }
        if req.seed is not None:
            body["seed"] = req.seed
        last_error = ""
        for attempt in range(self.max_retries + 1):
            if attempt:
                await asyncio.sleep(min(30.0, self.backoff_s * 2 ** (attempt - 1)))
            async with semaphore:
                self.num_sent += 1
                try:
                    completion = await client.chat.completions.create(**body, extra_body=self.extra_body or None)
                except (openai.APITimeoutError, openai.APIConnectionError) as exc:
                    last_error = f"{type(exc).__name__}: {exc}"
                    continue
                except openai.APIStatusError as exc:
                    last_error = f"HTTP {exc.status_code}: {exc.message}"
                    if exc.status_code == 429 or exc.status_code >= 500:
                        continue
                    return VLMResponse(text="", error=f"{who}: {last_error}", model=self._model)
            if not completion.choices or completion.choices[0].message.content is None:
                return VLMResponse(text="", error=f"{who}: the server returned no message content", model=self._model)
            return VLMResponse(text=completion.choices[0].message.content, model=self._model)
        return VLMResponse(text="", error=f"{who}: gave up after {self.max_retries + 1} attempts: {last_error}", model=self._model)

    def _image_part(self, image: bytes) -> dict[str, Any]:
        return {"type": "image_url", "image_url": {"url": to_data_url(bound_pixels(image, self.max_pixels))}}


def _run_coroutine(coro):
    """``asyncio.run`` that also works when the caller is already inside an event loop (runs in a thread)."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["value"] = asyncio.run(coro)
        except BaseException as exc:  # re-raised in the caller's thread
            box["error"] = exc

    thread = threading.Thread(target=target)
    thread.start()
    thread.join()
    if "error" in box:
        raise box["error"]
    return box["value"]
