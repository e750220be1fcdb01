"""A GeoPackage reader on the standard library: ``sqlite3`` + ``shapely.from_wkb``, no GDAL.

A GeoPackage (OGC 12-128r18) is an SQLite file. Feature tables are registered in
``gpkg_contents`` (``data_type = 'features'``) and ``gpkg_geometry_columns`` (geometry column name
and ``srs_id``); the spatial reference systems are rows of ``gpkg_spatial_ref_sys``. Each geometry
blob is a GeoPackage header (magic ``GP``, version, flags: bit 0 byte order, bits 1-3 envelope
kind 0-4 = 0/32/48/48/64 bytes, bit 4 empty; int32 ``srs_id``; the envelope doubles) followed by
standard WKB. Nothing is assumed about table or column names: the primary key comes from
``PRAGMA table_info`` and the geometry column from ``gpkg_geometry_columns``.

Coordinates are reprojected from a layer's stored CRS to a target CRS with :func:`transform`, which
supports WGS84 lon/lat (EPSG:4326) <-> WGS84 / UTM (EPSG:326zz north, 327zz south) with an exact
transverse Mercator (Krueger series to order 6, the accuracy class of PROJ's default ``tmerc``:
well below a millimetre inside a zone), and the identity. Any other pair raises, naming the file.
"""

from __future__ import annotations

import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from fte_pipeline.sources.base import SourceError

_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}

# WGS84 ellipsoid and the UTM projection constants.
_A = 6378137.0
_F = 1.0 / 298.257223563
_N = _F / (2.0 - _F)
_K0 = 0.9996
_FALSE_EASTING = 500000.0
_FALSE_NORTHING_SOUTH = 10000000.0


def _series() -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    n = _N
    n2, n3, n4, n5, n6 = n**2, n**3, n**4, n**5, n**6
    rect = _A / (1 + n) * (1 + n2 / 4 + n4 / 64 + n6 / 256)
    alpha = np.array([
        n / 2 - 2 * n2 / 3 + 5 * n3 / 16 + 41 * n4 / 180 - 127 * n5 / 288 + 7891 * n6 / 37800,
        13 * n2 / 48 - 3 * n3 / 5 + 557 * n4 / 1440 + 281 * n5 / 630 - 1983433 * n6 / 1935360,
        61 * n3 / 240 - 103 * n4 / 140 + 15061 * n5 / 26880 + 167603 * n6 / 181440,
        49561 * n4 / 161280 - 179 * n5 / 168 + 6601661 * n6 / 7257600,
        34729 * n5 / 80640 - 3418889 * n6 / 1995840,
        212378941 * n6 / 319334400,
    ])
    beta = np.array([
        n / 2 - 2 * n2 / 3 + 37 * n3 / 96 - n4 / 360 - 81 * n5 / 512 + 96199 * n6 / 604800,
        n2 / 48 + n3 / 15 - 437 * n4 / 1440 + 46 * n5 / 105 - 1118711 * n6 / 3870720,
        17 * n3 / 480 - 37 * n4 / 840 - 209 * n5 / 4480 + 5569 * n6 / 90720,
        4397 * n4 / 161280 - 11 * n5 / 504 - 830251 * n6 / 7257600,
        4583 * n5 / 161280 - 108847 * n6 / 3991680,
        20648693 * n6 / 638668800,
    ])
    delta = np.array([
        2 * n - 2 * n2 / 3 - 2 * n3 + 116 * n4 / 45 + 26 * n5 / 45 - 2854 * n6 / 675,
        7 * n2 / 3 - 8 * n3 / 5 - 227 * n4 / 45 + 2704 * n5 / 315 + 2323 * n6 / 945,
        56 * n3 / 15 - 136 * n4 / 35 - 1262 * n5 / 105 + 73814 * n6 / 2835,
        4279 * n4 / 630 - 332 * n5 / 35 - 399572 * n6 / 14175,
        4174 * n5 / 315 - 144838 * n6 / 6237,
        601676 * n6 / 22275,
    ])
    return rect, alpha, beta, delta


_RECT, _ALPHA, _BETA, _DELTA = _series()
_J2 = 2.0 * np.arange(1, 7)


def _utm_zone(epsg: int) -> tuple[float, bool] | None:
    """(central meridian in degrees, north) of a WGS84 / UTM EPSG code, else None."""
    if 32601 <= epsg <= 32660 or 32701 <= epsg <= 32760:
        zone = epsg % 100
        return (zone - 1) * 6 - 180 + 3, epsg < 32700
    return None


def lonlat_to_utm(lon: np.ndarray, lat: np.ndarray, epsg: int) -> tuple[np.ndarray, np.ndarray]:
    """Easting, northing (m) of WGS84 lon/lat (degrees) in the UTM zone ``epsg`` (326zz / 327zz)."""
    lon0, north = _utm_zone(epsg)  # type: ignore[misc]
    phi = np.radians(np.asarray(lat, dtype=np.float64))
    lam = np.radians(np.asarray(lon, dtype=np.float64) - lon0)
    e = 2 * np.sqrt(_N) / (1 + _N)
    t = np.sinh(np.arctanh(np.sin(phi)) - e * np.arctanh(e * np.sin(phi)))
    xi = np.arctan2(t, np.cos(lam))
    eta = np.arctanh(np.sin(lam) / np.sqrt(1 + t * t))
    j = _J2.reshape((-1,) + (1,) * xi.ndim)
    a = _ALPHA.reshape(j.shape)
    east = _FALSE_EASTING + _K0 * _RECT * (eta + (a * np.cos(j * xi) * np.sinh(j * eta)).sum(axis=0))
    north_m = _K0 * _RECT * (xi + (a * np.sin(j * xi) * np.cosh(j * eta)).sum(axis=0))
    return east, north_m + (0.0 if north else _FALSE_NORTHING_SOUTH)


def utm_to_lonlat(east: np.ndarray, north_m: np.ndarray, epsg: int) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 lon/lat (degrees) of UTM easting/northing (m) in zone ``epsg`` (the inverse of :func:`lonlat_to_utm`)."""
    lon0, north = _utm_zone(epsg)  # type: ignore[misc]
    y = np.asarray(north_m, dtype=np.float64) - (0.0 if north else _FALSE_NORTHING_SOUTH)
    xi = y / (_K0 * _RECT)
    eta = (np.asarray(east, dtype=np.float64) - _FALSE_EASTING) / (_K0 * _RECT)
    j = _J2.reshape((-1,) + (1,) * xi.ndim)
    b = _BETA.reshape(j.shape)
    xi_p = xi - (b * np.sin(j * xi) * np.cosh(j * eta)).sum(axis=0)
    eta_p = eta - (b * np.cos(j * xi) * np.sinh(j * eta)).sum(axis=0)
    chi = np.arcsin(np.sin(xi_p) / np.cosh(eta_p))
    phi = chi + (_DELTA.reshape(j.shape) * np.sin(j * chi)).sum(axis=0)
    lam = np.arctan2(np.sinh(eta_p), np.cos(xi_p))
    return np.degrees(lam) + lon0, np.degrees(phi)


def parse_epsg(text: str) -> int | None:
    """The EPSG code of strings like ``"epsg:32611"`` / ``"EPSG:4326"``, else None."""
    head, _, code = str(text).strip().partition(":")
    return int(code) if head.lower() == "epsg" and code.strip().isdigit() else None


def transform(xy: np.ndarray, source_epsg: int, target_epsg: int) -> np.ndarray:
    """(n, 2) points reprojected from ``source_epsg`` to ``target_epsg`` (x = lon / easting)."""
    xy = np.asarray(xy, dtype=np.float64)
    if source_epsg == target_epsg:
        return xy.copy()
    if source_epsg == 4326 and _utm_zone(target_epsg):
        return np.stack(lonlat_to_utm(xy[:, 0], xy[:, 1], target_epsg), axis=1)
    if target_epsg == 4326 and _utm_zone(source_epsg):
        return np.stack(utm_to_lonlat(xy[:, 0], xy[:, 1], source_epsg), axis=1)
    raise ValueError(f"unsupported reprojection EPSG:{source_epsg} -> EPSG:{target_epsg}")


@dataclass
class Layer:
    """One feature (or attribute) table.

    Attributes:
        fids: (n,) int64 feature ids (the table's INTEGER PRIMARY KEY).
        geometries: (n,) shapely geometries in the stored CRS, or None for an attribute table.
        columns: column name -> (n,) values (object arrays; NULL is None).
        epsg: EPSG code of the stored CRS (None for attribute tables).
    """

    fids: np.ndarray
    geometries: np.ndarray | None
    columns: dict[str, np.ndarray]
    epsg: int | None


def _wkb_of(blob: bytes, path: Path, layer: str) -> bytes | None:
    """The WKB payload of a GeoPackage geometry blob (None when flagged empty)."""
    if blob is None:
        return None
    if len(blob) < 8 or blob[:2] != b"GP":
        raise SourceError(path, "geometry blob lacks the GeoPackage 'GP' header", field=f"{layer}.geometry")
    flags = blob[3]
    kind = (flags >> 1) & 0x7
    if kind not in _ENVELOPE_BYTES:
        raise SourceError(path, f"geometry header has invalid envelope kind {kind}", field=f"{layer}.geometry")
    if flags & 0x10:
        return None
    return bytes(blob[8 + _ENVELOPE_BYTES[kind] :])


class GeoPackage:
    """Read access to the layers of one ``.gpkg`` file (read-only, via an SQLite ``file:`` URI)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise SourceError(self.path, "GeoPackage file not found")
        try:
            self._db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True)
            self._contents = {
                str(name): str(kind)
                for name, kind in self._db.execute("SELECT table_name, data_type FROM gpkg_contents")
            }
            self._geometry = {
                str(t): (str(c), int(s))
                for t, c, s in self._db.execute("SELECT table_name, column_name, srs_id FROM gpkg_geometry_columns")
            }
            self._srs = {
                int(srs): (str(org or ""), int(code) if code is not None else None)
                for srs, org, code in self._db.execute(
                    "SELECT srs_id, organization, organization_coordsys_id FROM gpkg_spatial_ref_sys"
                )
            }
        except sqlite3.DatabaseError as exc:
            raise SourceError(self.path, f"not a readable GeoPackage ({exc})") from None

    def close(self) -> None:
        self._db.close()

    def layers(self) -> list[str]:
        """Names of the registered feature and attribute tables."""
        return sorted(self._contents)

    def epsg(self, layer: str) -> int:
        """EPSG code of ``layer``'s stored CRS, from ``gpkg_geometry_columns`` + ``gpkg_spatial_ref_sys``."""
        _, srs_id = self._geometry[layer]
        org, code = self._srs.get(srs_id, ("", None))
        if org.lower() != "epsg" or code is None:
            raise SourceError(self.path, f"srs_id {srs_id} is not an EPSG CRS ({org!r}, {code!r})", field=f"{layer}.srs_id")
        return code

    def read(self, layer: str, columns: tuple[str, ...] = ()) -> Layer:
        """The rows of ``layer`` sorted by FID, with ``columns`` (all must exist)."""
        if layer not in self._contents:
            raise SourceError(self.path, f"layer {layer!r} is missing (has: {', '.join(self.layers())})", field=layer)
        info = list(self._db.execute(f'PRAGMA table_info("{layer}")'))
        names = [str(r[1]) for r in info]
        pk = [str(r[1]) for r in info if r[5]]
        missing = [c for c in columns if c not in names]
        if missing:
            raise SourceError(self.path, f"layer {layer!r} lacks column(s) {missing}", field=f"{layer}.{missing[0]}")
        geom = self._geometry.get(layer)
        select = ([f'"{pk[0]}"'] if pk else ["rowid"]) + [f'"{c}"' for c in columns] + ([f'"{geom[0]}"'] if geom else [])
        order = f'"{pk[0]}"' if pk else "rowid"
        rows = list(self._db.execute(f'SELECT {", ".join(select)} FROM "{layer}" ORDER BY {order}'))
        fids = np.array([int(r[0]) for r in rows], dtype=np.int64)
        cols = {}
        for k, c in enumerate(columns):
            arr = np.empty(len(rows), dtype=object)
            arr[:] = [r[1 + k] for r in rows]
            cols[c] = arr
        geometries = None
        epsg = None
        if geom:
            epsg = self.epsg(layer)
            wkb = [_wkb_of(r[-1], self.path, layer) for r in rows]
            geometries = np.empty(len(rows), dtype=object)
            try:
                geometries[:] = [None if w is None else shapely.from_wkb(w) for w in wkb]
            except shapely.errors.GEOSException as exc:
                raise SourceError(self.path, f"bad WKB geometry ({exc})", field=f"{layer}.geometry") from None
        return Layer(fids=fids, geometries=geometries, columns=cols, epsg=epsg)


def geometry_header(srs_id: int, envelope: tuple[float, float, float, float] | None) -> bytes:
    """A little-endian GeoPackage geometry header (with an xy envelope when given)."""
    flags = 0x01 | ((1 << 1) if envelope is not None else 0)
    head = b"GP" + bytes([0, flags]) + struct.pack("<i", srs_id)
    return head + (struct.pack("<4d", *envelope) if envelope is not None else b"")
