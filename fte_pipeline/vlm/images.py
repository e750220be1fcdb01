"""Encoded-image helpers for VLM requests: format sniffing, data URLs, decoding, client-side pixel bounds."""

from __future__ import annotations

import base64
import io
import math

from PIL import Image

_SIGNATURES = {b"\xff\xd8\xff": "jpeg", b"\x89PNG\r\n\x1a\n": "png"}


def image_format(data: bytes) -> str:
    """"jpeg" or "png" from the file signature; ValueError for anything else."""
    for magic, name in _SIGNATURES.items():
        if data[: len(magic)] == magic:
            return name
    raise ValueError(f"image is neither JPEG nor PNG (first bytes {data[:8]!r}, {len(data)} bytes)")


def to_data_url(data: bytes) -> str:
    """``data:image/<fmt>;base64,...`` for an encoded JPEG/PNG (the OpenAI/vLLM image_url form)."""
    return f"data:image/{image_format(data)};base64,{base64.b64encode(data).decode('ascii')}"


def decode_image(data: bytes) -> Image.Image:
    """An RGB PIL image from JPEG/PNG bytes; ValueError naming the problem if it does not decode."""
    image_format(data)
    try:
        with Image.open(io.BytesIO(data)) as im:
            return im.convert("RGB")
    except OSError as exc:
        raise ValueError(f"image does not decode: {exc}") from exc


def bound_pixels(data: bytes, max_pixels: int | None) -> bytes:
    """Downscales an encoded image so width * height <= ``max_pixels`` (aspect kept), same format.

    Returns ``data`` unchanged when it already fits or ``max_pixels`` is falsy; otherwise re-encodes
    deterministically (JPEG quality 90 / PNG), so equal inputs give equal bytes and equal cache keys.
    """
    if not max_pixels:
        return data
    fmt = image_format(data)
    with Image.open(io.BytesIO(data)) as im:
        w, h = im.size
        if w * h <= max_pixels:
            return data
        scale = math.sqrt(max_pixels / (w * h))
        size = (max(1, int(w * scale)), max(1, int(h * scale)))
        small = im.convert("RGB").resize(size, Image.BICUBIC)
    buf = io.BytesIO()
    if fmt == "jpeg":
        small.save(buf, format="JPEG", quality=90)
    else:
        small.save(buf, format="PNG")
    return buf.getvalue()
