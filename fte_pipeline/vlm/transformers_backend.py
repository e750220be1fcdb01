"""Backend running a local Qwen2.5-VL-family checkpoint folder with Hugging Face transformers.

The folder is what ``save_pretrained`` writes for a model, its tokenizer (with a chat template) and its
image processor (``preprocessor_config.json``). Preprocessing is done here from those two parts rather
than through ``AutoProcessor``, because the Qwen2-VL processor also insists on a video processor that
needs torchvision; the steps are the processor's: render the chat template with one vision placeholder
per image, run the image processor (patches + ``image_grid_thw``), expand each ``<|image_pad|>`` to
``prod(grid_thw) / merge_size**2`` tokens, tokenize with left padding and mark image tokens in
``mm_token_type_ids`` (used by the model's 3-D rotary positions).

Requests are grouped by sampling settings (temperature, seed, max_tokens) and generated in batches of
``batch_size``; greedy decoding when ``temperature == 0``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fte_pipeline.vlm.base import VLMBackend, VLMRequest, VLMResponse, chat_messages
from fte_pipeline.vlm.cache import ResponseCache
from fte_pipeline.vlm.images import bound_pixels, decode_image


def _folder_chat_template(path: Path) -> str:
    """The processor-level chat template of a checkpoint (``chat_template.jinja`` or ``chat_template.json``)."""
    import json

    if (path / "chat_template.jinja").is_file():
        return (path / "chat_template.jinja").read_text(encoding="utf-8")
    if (path / "chat_template.json").is_file():
        template = json.loads((path / "chat_template.json").read_text(encoding="utf-8")).get("chat_template")
        if isinstance(template, str) and template:
            return template
    raise ValueError(f"transformers backend: {path} has no chat template (tokenizer, chat_template.jinja or chat_template.json)")


class TransformersBackend(VLMBackend):
    """Batched local generation.

    Args:
        model: checkpoint folder (model + tokenizer + image processor).
        device: "cpu", "cuda", "cuda:1", ... or "auto" (cuda when available).
        dtype: "auto" (bfloat16 on cuda, float32 on cpu), "float32", "bfloat16" or "float16".
        batch_size: requests per ``generate`` call.
        cache_dir: folder of the response cache; None disables caching.
        max_pixels: downscale images to at most this many pixels before the image processor (None: as is).
    """

    name = "transformers"

    def __init__(
        self,
        model: str | Path,
        device: str = "auto",
        dtype: str = "auto",
        batch_size: int = 8,
        cache_dir: str | Path | None = None,
        max_pixels: int | None = None,
    ):
        import torch
        from transformers import AutoImageProcessor, AutoModelForImageTextToText, AutoTokenizer

        path = Path(model)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"transformers backend: {path} is not a checkpoint folder (no config.json)")
        if batch_size < 1:
            raise ValueError(f"transformers backend: batch_size must be >= 1, got {batch_size}")
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if dtype == "auto":
            torch_dtype = torch.bfloat16 if device.startswith("cuda") else torch.float32
        else:
            torch_dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[dtype]
        self._model_name = str(path.resolve())
        self.device = device
        self.batch_size = batch_size
        self.max_pixels = max_pixels
        self.cache = ResponseCache(cache_dir) if cache_dir else None
        self.tokenizer = AutoTokenizer.from_pretrained(path)
        self.tokenizer.padding_side = "left"
        if self.tokenizer.pad_token is None:
            self.tokenizer.pad_token = self.tokenizer.eos_token
        if not self.tokenizer.chat_template:
            self.tokenizer.chat_template = _folder_chat_template(path)
        self.image_processor = AutoImageProcessor.from_pretrained(path)
        self.net = AutoModelForImageTextToText.from_pretrained(path, dtype=torch_dtype).to(device).eval()
        self.image_token_id = int(self.net.config.image_token_id)
        self.image_token = self.tokenizer.convert_ids_to_tokens(self.image_token_id)
        self.merge_size = int(self.image_processor.merge_size)

    @property
    def model(self) -> str:
        return self._model_name

    def generate(self, requests: list[VLMRequest]) -> list[VLMResponse]:
        results: list[VLMResponse | None] = [None] * len(requests)
        keys = [req.cache_key(self._model_name) for req in requests]
        groups: dict[tuple, list[int]] = {}
        for i, (req, key) in enumerate(zip(requests, keys)):
            text = self.cache.get(key) if self.cache is not None else None
            if text is not None:
                results[i] = VLMResponse(text=text, cached=True, model=self._model_name)
                continue
            seed = req.seed if req.temperature > 0 else None
            groups.setdefault((req.temperature, seed, req.max_tokens), []).append(i)
        for (temperature, seed, max_tokens), indices in groups.items():
            for start in range(0, len(indices), self.batch_size):
                batch = indices[start : start + self.batch_size]
                for i, response in zip(batch, self._generate_batch([requests[i] for i in batch], temperature, seed, max_tokens)):
                    results[i] = response
                    if self.cache is not None and response.ok:
                        self.cache.put(keys[i], response.text, self._model_name)
        return [r for r in results if r is not None]

    def _generate_batch(
        self, requests: list[VLMRequest], temperature: float, seed: int | None, max_tokens: int
    ) -> list[VLMResponse]:
        import torch

        out: list[VLMResponse | None] = [None] * len(requests)
        texts, images, live = [], [], []
        for j, req in enumerate(requests):
            try:
                decoded = [decode_image(bound_pixels(img, self.max_pixels)) for img in req.images]
            except (ValueError, OSError) as exc:
                out[j] = VLMResponse(text="", error=f"request {req.key or '?'}: bad image: {exc}", model=self._model_name)
                continue
            messages = chat_messages(req, lambda _img: {"type": "image"})
            texts.append(self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True))
            images.extend(decoded)
            live.append(j)
        if not live:
            return [r for r in out if r is not None]
        try:
            inputs = self._encode(texts, images)
            kwargs: dict[str, Any] = {"max_new_tokens": max_tokens, "do_sample": temperature > 0}
            if temperature > 0:
                kwargs["temperature"] = temperature
                if seed is not None:
                    torch.manual_seed(seed)
            else:
                kwargs.update(temperature=None, top_p=None, top_k=None)
            with torch.inference_mode():
                generated = self.net.generate(**inputs, **kwargs, pad_token_id=self.tokenizer.pad_token_id)
            new_tokens = generated[:, inputs["input_ids"].shape[1] :]
            decoded_text = self.tokenizer.batch_decode(new_tokens, skip_special_tokens=True)
            for j, text in zip(live, decoded_text):
                out[j] = VLMResponse(text=text.strip(), model=self._model_name)
        except Exception as exc:  # e.g. out of memory: fail this batch's requests, keep going
            for j in live:
                out[j] = VLMResponse(
                    text="", error=f"request {requests[j].key or '?'}: generation failed: {type(exc).__name__}: {exc}",
                    model=self._model_name,
                )
        return [r for r in out if r is not None]

    def _encode(self, texts: list[str], images: list) -> dict[str, Any]:
        """Token ids (left padded) with each image placeholder expanded to its merged-patch count."""
        import torch

        batch: dict[str, Any] = {}
        if images:
            pixels = self.image_processor(images=images, return_tensors="pt")
            grids = pixels["image_grid_thw"]
            counts = iter((grids.prod(dim=-1) // self.merge_size**2).tolist())
            expanded = []
            for text in texts:
                pieces = text.split(self.image_token)
                rebuilt = pieces[0]
                for piece in pieces[1:]:
                    rebuilt += self.image_token * next(counts) + piece
                expanded.append(rebuilt)
            texts = expanded
            batch["pixel_values"] = pixels["pixel_values"].to(self.device, dtype=self.net.dtype)
            batch["image_grid_thw"] = grids.to(self.device)
        tokens = self.tokenizer(texts, padding=True, return_tensors="pt", add_special_tokens=False)
        batch["input_ids"] = tokens["input_ids"].to(self.device)
        batch["attention_mask"] = tokens["attention_mask"].to(self.device)
        batch["mm_token_type_ids"] = (tokens["input_ids"] == self.image_token_id).to(torch.int32).to(self.device)
        return batch

    def close(self) -> None:
        self.net = None
