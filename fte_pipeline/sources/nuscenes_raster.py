"""nuScenes drivable-area rasters -> drivable-area polygons (with holes) in global map coordinates.

The nuScenes map expansion ships one binary PNG per map location (the semantic prior): 8-bit
grayscale, 0 / 255, 0.1 m per pixel, origin at the bottom-left, so pixel (col, row) covers
global (x, y) = (col * 0.1, (H - row) * 0.1). Decoding the largest one as an image needs ~1.2 GB,
so :func:`load_packed_raster` streams the PNG scanlines through zlib and keeps the map as packed
bits (1 bit per pixel, <= 150 MB), once per map and process (small LRU cache). A log then
unpacks only its extent plus a margin, traces it with ``cv2.findContours`` (two-level hierarchy:
shells and their holes), simplifies the rings slightly and returns them in global metres.
"""

from __future__ import annotations

import hashlib
import struct
import threading
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fte_pipeline.sources.base import SourceError

#: metres per pixel of the nuScenes drivable-area rasters.
RESOLUTION = 0.1

#: map location -> raster file name (nuScenes map expansion, see data/README).
MAP_RASTER_FILES = {
    "singapore-onenorth": "53992ee3023e5494b90c316c183be829.png",
    "boston-seaport": "36092f0b03a857c6a3403e25b4b7aab3.png",
    "singapore-hollandvillage": "37819e65e09e5547b8a3ceaefba56bb2.png",
    "singapore-queenstown": "93406b464a165eaba6d9de76ca09f5da.png",
}

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@dataclass
class PackedRaster:
    """A binary raster as packed bits.

    Attributes:
        bits: (H, ceil(W / 8)) uint8, ``np.packbits`` of each row (1 = drivable).
        width, height: raster size in pixels.
        path: the PNG it came from.
    """

    bits: np.ndarray
    width: int
    height: int
    path: Path

    def crop(self, col0: int, row0: int, col1: int, row1: int) -> np.ndarray:
        """(row1 - row0, col1 - col0) uint8 0/1 mask of pixels [row0:row1, col0:col1] (clipped to the raster)."""
        col0, col1 = max(col0, 0), min(col1, self.width)
        row0, row1 = max(row0, 0), min(row1, self.height)
        if col1 <= col0 or row1 <= row0:
            return np.zeros((0, 0), dtype=np.uint8)
        block = self.bits[row0:row1, col0 // 8 : (col1 + 7) // 8]
        return np.unpackbits(block, axis=1)[:, col0 % 8 : col0 % 8 + (col1 - col0)]


def _png_chunks(data: bytes, path: Path):
    if not data.startswith(_PNG_SIGNATURE):
        raise SourceError(path, "not a PNG file")
    pos = len(_PNG_SIGNATURE)
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        if pos + 12 + length > len(data):
            raise SourceError(path, f"truncated PNG chunk {kind!r} at byte {pos}")
        yield kind, data[pos + 8 : pos + 8 + length]
        pos += 12 + length


class _NeedsFullDecode(Exception):
    """The streaming decoder met a PNG feature it does not handle (Average / Paeth filters)."""


def _unfilter_rows(rows: np.ndarray, prev: np.ndarray, path: Path) -> np.ndarray:
    """Reverses PNG filters None (0), Sub (1) and Up (2) for 8-bit grayscale scanlines.

    Args:
        rows: (n, 1 + W) uint8 filtered scanlines (filter byte first).
        prev: (W,) uint8 the reconstructed row above the first one (zeros at the top).
    Returns:
        (n, W) uint8 pixel values.
    """
    filters = rows[:, 0]
    out = rows[:, 1:].copy()
    if np.any(filters > 2):
        raise _NeedsFullDecode(f"PNG filter type {int(filters[filters > 2][0])}")
    sub = filters == 1
    if sub.any():
        out[sub] = np.cumsum(out[sub], axis=1, dtype=np.uint8)
    for i in np.flatnonzero(filters == 2):  # Up depends on the previous reconstructed row
        out[i] += out[i - 1] if i > 0 else prev
    return out


def _decode_packed(data: bytes, path: Path) -> PackedRaster:
    """Decodes PNG ``data`` into packed bits (pixel > 127 -> 1).

    8-bit grayscale, non-interlaced PNGs using the None / Sub / Up filters (the nuScenes rasters use
    Sub only) are streamed scanline by scanline; anything else is decoded whole by OpenCV.
    """
    try:
        return _stream_decode(data, path)
    except _NeedsFullDecode as reason:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise SourceError(path, f"cannot decode PNG ({reason}; OpenCV could not read it either)") from None
        return PackedRaster(bits=np.packbits(image > 127, axis=1), width=image.shape[1], height=image.shape[0], path=path)


def _stream_decode(data: bytes, path: Path) -> PackedRaster:
    """Inflates and unfilters the scanlines in chunks, packing each chunk right away (no full image)."""
    chunks = _png_chunks(data, path)
    kind, header = next(chunks, (b"", b""))
    if kind != b"IHDR" or len(header) != 13:
        raise SourceError(path, "PNG without IHDR header")
    width, height, depth, color, _, _, interlace = struct.unpack(">IIBBBBB", header)
    if depth != 8 or color != 0 or interlace != 0:
        raise _NeedsFullDecode(f"depth={depth} color={color} interlace={interlace}")
    stride = width + 1
    bits = np.zeros((height, (width + 7) // 8), dtype=np.uint8)
    inflater = zlib.decompressobj()
    pending = b""
    row = 0
    prev = np.zeros(width, dtype=np.uint8)

    def consume(buffer: bytes) -> bytes:
        nonlocal row, prev
        count = min(len(buffer) // stride, height - row)
        if count:
            filtered = np.frombuffer(buffer, dtype=np.uint8, count=count * stride).reshape(count, stride)
            pixels = _unfilter_rows(filtered, prev, path)
            bits[row : row + count] = np.packbits(pixels > 127, axis=1)
            prev = pixels[-1]
            row += count
        return buffer[count * stride :]

    try:
        for kind, payload in chunks:
            if kind == b"IDAT":
                pending = consume(pending + inflater.decompress(payload, 64 * stride))
                while inflater.unconsumed_tail:
                    pending = consume(pending + inflater.decompress(inflater.unconsumed_tail, 64 * stride))
            elif kind == b"IEND":
                break
        pending = consume(pending + inflater.flush())
    except zlib.error as exc:
        raise SourceError(path, f"corrupt PNG image data: {exc}") from None
    if row != height:
        raise SourceError(path, f"truncated PNG: decoded {row} of {height} rows")
    return PackedRaster(bits=bits, width=width, height=height, path=path)


_CACHE: OrderedDict[str, PackedRaster] = OrderedDict()
_CACHE_LOCK = threading.Lock()
#: how many decoded maps stay in memory (packed: up to ~150 MB each).
CACHE_SIZE = 2


def load_packed_raster(path: str | Path) -> PackedRaster:
    """The packed raster at ``path``, decoded at most once per process while it stays in the LRU cache.

    The cache is keyed by the file's content hash, so copies of one map (e.g. the bundled sample and
    the full data) share one decode.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SourceError(path, f"cannot read raster: {exc}") from None
    key = hashlib.sha1(data).hexdigest()
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
        raster = _decode_packed(data, path)
        _CACHE[key] = raster
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)
        return raster


def clear_cache() -> None:
    """Drops every cached raster."""
    with _CACHE_LOCK:
        _CACHE.clear()


def raster_path(raster_dir: str | Path, map_location: str) -> Path | None:
    """The raster file of ``map_location`` under ``raster_dir``, or None if unknown / absent."""
    name = MAP_RASTER_FILES.get(map_location)
    if name is None:
        return None
    path = Path(raster_dir) / name
    return path if path.is_file() else None


def drivable_polygons(
    raster: PackedRaster,
    xy_min: np.ndarray,
    xy_max: np.ndarray,
    margin: float = 120.0,
    simplify_tolerance: float = 0.2,
    min_area: float = 1.0,
) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """Drivable-area polygons covering the box [xy_min - margin, xy_max + margin] (global metres).

    Args:
        raster: the map's packed raster.
        xy_min, xy_max: (2,) corners of the log's extent in global x, y (metres).
        margin: metres added around the extent.
        simplify_tolerance: Douglas-Peucker tolerance in metres.
        min_area: shells and holes smaller than this (m^2) are dropped.
    Returns:
        [(shell (n, 2), [hole (h, 2), ...]), ...] rings in global metres, first point not repeated;
        polygons are clipped at the crop border.
    """
    x0, y0 = np.asarray(xy_min, dtype=np.float64) - margin
    x1, y1 = np.asarray(xy_max, dtype=np.float64) + margin
    col0, col1 = int(np.floor(x0 / RESOLUTION)), int(np.ceil(x1 / RESOLUTION))
    row0, row1 = int(np.floor(raster.height - y1 / RESOLUTION)), int(np.ceil(raster.height - y0 / RESOLUTION))
    col0, row0 = max(col0, 0), max(row0, 0)
    mask = raster.crop(col0, row0, col1, row1)
    if mask.size == 0 or not mask.any():
        return []
    # one pixel of background around the crop so that clipped regions close at the border
    mask = cv2.copyMakeBorder(mask, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hierarchy is None:
        return []
    epsilon_px = simplify_tolerance / RESOLUTION
    min_area_px = min_area / RESOLUTION**2

    def to_global(contour: np.ndarray) -> np.ndarray:
        pts = contour.reshape(-1, 2).astype(np.float64)
        cols = pts[:, 0] - 1 + col0 + 0.5
        rows = pts[:, 1] - 1 + row0 + 0.5
        return np.stack([cols * RESOLUTION, (raster.height - rows) * RESOLUTION], axis=1)

    shells: dict[int, tuple[np.ndarray, list[np.ndarray]]] = {}
    links = hierarchy[0]
    for i in np.flatnonzero(links[:, 3] == -1):
        if cv2.contourArea(contours[i]) >= min_area_px:
            ring = cv2.approxPolyDP(contours[i], epsilon_px, True)
            if len(ring) >= 3:
                shells[int(i)] = (to_global(ring), [])
    for i in np.flatnonzero(links[:, 3] >= 0):
        parent = int(links[i, 3])
        if parent in shells and cv2.contourArea(contours[i]) >= min_area_px:
            ring = cv2.approxPolyDP(contours[i], epsilon_px, True)
            if len(ring) >= 3:
                shells[parent][1].append(to_global(ring))
    return [shells[i] for i in sorted(shells)]
