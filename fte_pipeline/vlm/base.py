"""One VLM interface for every consumer (the challenging-scene filter, the chain-of-thought teacher).

A consumer builds :class:`VLMRequest` objects (a prompt, encoded images, an optional system prompt and
few-shot (user, assistant) turns) and calls :meth:`VLMBackend.generate` on a whole batch; the backend
returns one :class:`VLMResponse` per request, in order. A failed request never raises: its response
carries ``error`` (and ``text == ""``) so one bad item cannot sink a batch.

Backends (see :func:`get_backend`):

* ``"openai"``: any OpenAI-compatible chat-completions server (vLLM serving Qwen2.5-VL in production).
* ``"transformers"``: a local Qwen2.5-VL-family checkpoint folder, batched generation on CPU or GPU.
* ``"heuristic"``: model-free; the consumer supplies an answer function (e.g. the filter's map rules).
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import os
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable


@dataclass
class VLMRequest:
    """One chat request.

    Attributes:
        prompt: the user text of the final turn (no ``<image>`` placeholder: images are separate parts).
        images: encoded images (JPEG or PNG bytes) shown before the final prompt, in order.
        system: optional system prompt.
        max_tokens: maximum new tokens to generate.
        temperature: sampling temperature; 0.0 means greedy decoding.
        few_shot: optional earlier (user text, assistant text) turns, text only, sent before the final turn.
        seed: optional sampling seed (used when ``temperature > 0``: vLLM honours a per-request seed, the
            transformers backend seeds torch); part of the cache key, so resampling with a new seed is a new request.
        key: optional caller id (e.g. the scene token) carried through for the heuristic backend and logs;
            not part of the cache key.
    """

    prompt: str
    images: list[bytes] = field(default_factory=list)
    system: str | None = None
    max_tokens: int = 512
    temperature: float = 0.0
    few_shot: list[tuple[str, str]] | None = None
    seed: int | None = None
    key: str | None = None

    def cache_key(self, model: str) -> str:
        """sha256 hex of (model, system, few-shot turns, prompt, sampling, image hashes): equal requests share it."""
        h = hashlib.sha256()
        sampling = f"{self.max_tokens}|{self.temperature!r}|{self.seed!r}"
        for part in (model, self.system or "", self.prompt, sampling):
            h.update(part.encode("utf-8"))
            h.update(b"\x00")
        for user, assistant in self.few_shot or []:
            h.update(user.encode("utf-8") + b"\x01" + assistant.encode("utf-8") + b"\x00")
        for image in self.images:
            h.update(hashlib.sha256(image).digest())
        return h.hexdigest()


@dataclass
class VLMResponse:
    """The answer to one request.

    Attributes:
        text: the generated text ("" on error).
        error: None on success, else a message naming the request and the cause.
        cached: True if the answer came from the on-disk cache without calling the model.
        model: the model name / checkpoint that produced the text.
    """

    text: str
    error: str | None = None
    cached: bool = False
    model: str = ""

    @property
    def ok(self) -> bool:
        return self.error is None


def chat_messages(request: VLMRequest, image_part: Callable[[bytes], dict[str, Any]]) -> list[dict[str, Any]]:
    """OpenAI-style chat messages: [system], few-shot (user, assistant) text turns, then the final user turn
    holding one ``image_part(image)`` per image followed by the prompt text."""
    messages: list[dict[str, Any]] = []
    if request.system:
        messages.append({"role": "system", "content": request.system})
    for user, assistant in request.few_shot or []:
        messages.append({"role": "user", "content": [{"type": "text", "text": user}]})
        messages.append({"role": "assistant", "content": [{"type": "text", "text": assistant}]})
    content = [image_part(image) for image in request.images] + [{"type": "text", "text": request.prompt}]
    messages.append({"role": "user", "content": content})
    return messages


class VLMBackend(ABC):
    """A text generator conditioned on images. Subclasses implement :meth:`generate`."""

    #: backend name as given to :func:`get_backend`.
    name: str = ""

    @property
    @abstractmethod
    def model(self) -> str:
        """The model identifier recorded with every response (and in cache keys)."""

    @abstractmethod
    def generate(self, requests: list[VLMRequest]) -> list[VLMResponse]:
        """One response per request, same order. Never raises for a per-request problem."""

    def close(self) -> None:
        """Releases clients / models. Safe to call twice."""


def get_backend(name: str, **options: Any) -> VLMBackend:
    """Builds a backend by name.

    Args:
        name: "openai", "transformers" or "heuristic".
        options: keyword arguments of that backend's constructor
            (:class:`~fte_pipeline.vlm.openai_backend.OpenAIBackend`,
            :class:`~fte_pipeline.vlm.transformers_backend.TransformersBackend`,
            :class:`HeuristicBackend`).
    """
    if name == "openai":
        from fte_pipeline.vlm.openai_backend import OpenAIBackend

        return OpenAIBackend(**options)
    if name == "transformers":
        from fte_pipeline.vlm.transformers_backend import TransformersBackend

        return TransformersBackend(**options)
    if name == "heuristic":
        return HeuristicBackend(**options)
    raise ValueError(f"unknown VLM backend {name!r}; expected one of: openai, transformers, heuristic")


class HeuristicBackend(VLMBackend):
    """Model-free backend: answers each request with ``answer_fn(request)``.

    The consumer owns the rules (the filter stage passes a function that reads the scene's map and
    agents, looked up by ``request.key``); this class only gives them the common interface.
    An exception in ``answer_fn`` becomes that request's ``error``.
    """

    name = "heuristic"

    def __init__(self, answer_fn: Callable[[VLMRequest], str], model: str = "heuristic"):
        self._answer_fn = answer_fn
        self._model = model

    @property
    def model(self) -> str:
        return self._model

    def generate(self, requests: list[VLMRequest]) -> list[VLMResponse]:
        out = []
        for req in requests:
            try:
                out.append(VLMResponse(text=self._answer_fn(req), model=self._model))
            except Exception as exc:  # one bad request must not sink the batch
                out.append(VLMResponse(text="", error=f"request {req.key or '?'}: {type(exc).__name__}: {exc}", model=self._model))
        return out


log = logging.getLogger("fte.vlm")


#: The most backends (distinct option sets) a process keeps; the least recently used is closed on eviction.
SHARED_BACKENDS = 2
_shared: "collections.OrderedDict[tuple[str, str], VLMBackend]" = collections.OrderedDict()
_shared_lock = threading.Lock()


def shared_backend(name: str, options: dict[str, Any]) -> VLMBackend:
    """The process's backend for ``name`` and ``options`` (JSON-like values), built on first use and kept: a
    checkpoint loads once for all the shards a process runs (a Ray actor's, or a local run's), not once per shard.
    The :data:`SHARED_BACKENDS` most recently used option sets are kept; an evicted one is closed (its model or
    client released). Callers must not :meth:`~VLMBackend.close` it."""
    key = (name, json.dumps(options, sort_keys=True, default=str))
    with _shared_lock:
        backend = _shared.get(key)
        if backend is not None:
            _shared.move_to_end(key)
            return backend
        backend = get_backend(name, **json.loads(key[1]))
        log.info("model loaded: VLM backend %s in pid %d", name, os.getpid())
        _shared[key] = backend
        while len(_shared) > SHARED_BACKENDS:
            _, evicted = _shared.popitem(last=False)
            evicted.close()
        return backend
