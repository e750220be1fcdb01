"""Comfort sub-metrics on simulated states: v1.1 C, HEAD history comfort HC, two-frame extended comfort EC.

Savitzky-Golay filters (scipy ``savgol_filter`` semantics, mode "interp") are linear maps along time: each
(length, window, poly, deriv) filter is built once, exactly in rational arithmetic (no scipy import), as
banded rows (:func:`savgol_bands`) and applied by matmul here or row by row in the fused kernel.
"""

from __future__ import annotations

import functools
import math
from fractions import Fraction

import numpy as np

from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.ego_geometry import REAR_AXLE_TO_CENTER
from fte_pipeline.scoring.simulation import AX, AY, HEADING, YAW_ACCEL, YAW_RATE

MAX_ABS_MAG_JERK = 8.37
MAX_ABS_LAT_ACCEL = 4.89
MAX_LON_ACCEL = 2.40
MIN_LON_ACCEL = -4.05
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_YAW_RATE = 0.95
MAX_ABS_LON_JERK = 4.13
DT = 0.1


@functools.lru_cache(maxsize=None)
def _fit_rows(w: int, poly: int, deriv: int) -> list[list[float]]:
    """Weights on samples 0..w-1 of the ``deriv``-th derivative at z of their least-squares polynomial of
    degree ``poly`` (unit spacing), g(z)^T (V^T V)^-1 V^T computed exactly, then rounded; one row per
    z = 0, 1, .., w - 1, then the interior position (w - 1) / 2 (odd w) or w / 2 - 1/2 (even w)."""
    p = poly + 1
    # H = (V^T V)^-1 V^T by Gauss-Jordan elimination on [V^T V | V^T]
    aug = [[Fraction(sum(u ** (a + b) for u in range(w))) for b in range(p)] + [Fraction(u ** a) for u in range(w)]
           for a in range(p)]
    for col in range(p):
        piv = next(r for r in range(col, p) if aug[r][col] != 0)
        aug[col], aug[piv] = aug[piv], aug[col]
        aug[col] = [x / aug[col][col] for x in aug[col]]
        for r in range(p):
            if r != col and aug[r][col] != 0:
                f = aug[r][col]
                aug[r] = [x - f * y for x, y in zip(aug[r], aug[col])]
    h = [row[p:] for row in aug]
    half = w // 2
    rows = []
    for z in [Fraction(i) for i in range(w)] + [Fraction(2 * half - 1, 2) if w % 2 == 0 else Fraction(half)]:
        g = [Fraction(math.perm(k, deriv)) * z ** (k - deriv) if k >= deriv else Fraction(0) for k in range(p)]
        rows.append([float(sum((g[k] * h[k][u] for k in range(p)), Fraction(0))) for u in range(w)])
    return rows


@functools.lru_cache(maxsize=None)
def savgol_bands(n: int, window: int, poly: int, deriv: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Banded form of ``savgol_filter(x, min(window, n), poly, deriv, delta=0.1, mode="interp")`` on x (n,):
    (coef (n, w), start (n,) int64) with y_i = sum_j coef[i, j] x[start_i + j]. Rows within half a window of
    either end evaluate the polynomial fitted to the first / last w samples; interior rows the fit centred
    on them (half a sample late for even w, as scipy's convolution places it)."""
    w = min(window, n)
    half = w // 2
    centre = Fraction(2 * half - 1, 2) if w % 2 == 0 else Fraction(half)
    edge = _fit_rows(w, poly, deriv)
    start = np.array([0 if i < half else (n - w if i >= n - half else i - int(centre)) for i in range(n)], np.int64)
    coef = np.array([edge[i] if i < half else (edge[i - (n - w)] if i >= n - half else edge[w]) for i in range(n)])
    coef /= DT ** deriv
    coef.flags.writeable = False
    start.flags.writeable = False
    return coef, start


@functools.lru_cache(maxsize=None)
def savgol_matrix(n: int, window: int, poly: int, deriv: int = 0) -> np.ndarray:
    """(n, n) M with savgol_filter(x, min(window, n), poly, deriv, delta=0.1) == M @ x for x (n,)."""
    coef, start = savgol_bands(n, window, poly, deriv)
    m = np.zeros((n, n))
    for i in range(n):
        m[i, start[i] : start[i] + coef.shape[1]] = coef[i]
    return m


def _sg(x: np.ndarray, window: int, poly: int, deriv: int = 0) -> np.ndarray:
    return x @ savgol_matrix(x.shape[-1], window, poly, deriv).T


def phase_unwrap(heading: np.ndarray) -> np.ndarray:
    """nuPlan ``phase_unwrap``: removes 2 pi jumps by cumulative round(diff / 2 pi) along the last axis."""
    jumps = np.round(np.diff(heading, axis=-1) / (2 * np.pi))
    return heading - 2 * np.pi * np.concatenate([np.zeros(heading.shape[:-1] + (1,)), np.cumsum(jumps, axis=-1)], -1)


def _within(x: np.ndarray, lo: float | None, hi: float | None) -> np.ndarray:
    ok = np.ones(x.shape[:-1], dtype=bool)
    if lo is not None:
        ok &= (x > lo).all(axis=-1)
    if hi is not None:
        ok &= (x < hi).all(axis=-1)
    return ok


def _comfortable(lon_acc, lat_acc, jerk_mag, lon_jerk, heading) -> np.ndarray:
    h = phase_unwrap(heading)
    yaw_acc = np.round(_sg(h, 5, 3, 2), 8)
    yaw_rate = np.round(_sg(h, 5, 2, 1), 8)
    return (
        _within(lon_acc, MIN_LON_ACCEL, MAX_LON_ACCEL)
        & _within(np.abs(lat_acc), None, MAX_ABS_LAT_ACCEL)
        & _within(np.abs(jerk_mag), None, MAX_ABS_MAG_JERK)
        & _within(np.abs(lon_jerk), None, MAX_ABS_LON_JERK)
        & _within(np.abs(yaw_acc), None, MAX_ABS_YAW_ACCEL)
        & _within(np.abs(yaw_rate), None, MAX_ABS_YAW_RATE)
    )


def comfort_v1(states: np.ndarray) -> np.ndarray:
    """(K,) v1.1 C from (K, 41, 11) states (windows as NAVSIM v1.1 actually forwards them)."""
    ax, ay = states[..., AX], states[..., AY]
    n = states.shape[1]
    lon = np.round(_sg(ax, n, 2), 8)
    lat = np.round(_sg(ay, n, 2), 8)
    jerk = np.round(_sg(_sg(np.hypot(ax, ay), 8, 2), n, 2, 1), 8)
    lon_jerk = np.round(_sg(_sg(ax, 8, 2), n, 2, 1), 8)
    return _comfortable(lon, lat, jerk, lon_jerk, states[..., HEADING]).astype(np.float64)


def history_comfort(states: np.ndarray, history: np.ndarray | None) -> np.ndarray:
    """(K,) HEAD HC from (K, 41, 11) states padded in front with (H, 11) history states (None -> 1)."""
    if history is None:
        return np.ones(len(states))
    seq = np.concatenate([np.broadcast_to(history, (len(states),) + history.shape), states], axis=1)
    ax, ay = seq[..., AX], seq[..., AY]
    ax_c = ax + REAR_AXLE_TO_CENTER * seq[..., YAW_RATE] ** 2 + REAR_AXLE_TO_CENTER * seq[..., YAW_ACCEL]
    lon = np.round(_sg(ax_c, 8, 2), 8)
    lat = np.round(_sg(ay, 8, 2), 8)
    jerk = np.round(_sg(_sg(np.hypot(ax, ay), 8, 2), 15, 2, 1), 8)
    lon_jerk = np.round(_sg(_sg(ax_c, 8, 2), 15, 2, 1), 8)
    return _comfortable(lon, lat, jerk, lon_jerk, seq[..., HEADING]).astype(np.float64)


def extended_comfort(current: np.ndarray, previous: np.ndarray, dt_obs: float, config: ScorerConfig) -> np.ndarray:
    """(K,) EC in {0, 1} from (K, 41, 11) current and previous-frame states (any common rigid frame)."""
    if not 0.0 < dt_obs < 0.55:
        raise ValueError(f"previous frame must be 0 < dt < 0.55 s earlier, got {dt_obs}")
    overlap = int(round(dt_obs / DT))
    cur, prev = current[:, :-overlap], previous[:, overlap:]

    def features(s):
        acc = _sg(np.hypot(s[..., AX], s[..., AY]), 8, 2)
        h = phase_unwrap(s[..., HEADING])
        return acc, _sg(acc, 15, 2, 1), _sg(h, 5, 2, 1), _sg(h, 5, 2, 2)

    bounds = (config.ec_max_rms_acceleration, config.ec_max_rms_jerk, config.ec_max_rms_yaw_rate,
              config.ec_max_rms_yaw_accel)
    ok = np.ones(len(cur), dtype=bool)
    for fc, fp, bound in zip(features(cur), features(prev), bounds):
        ok &= np.sqrt(np.mean((fc - fp) ** 2, axis=1)) <= bound
    return ok.astype(np.float64)
