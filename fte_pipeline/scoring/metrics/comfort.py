"""Comfort sub-metrics on simulated states: v1.1 C, HEAD history comfort HC, two-frame extended comfort EC.

Savitzky-Golay filters (scipy ``savgol_filter``, mode "interp") are linear maps along time, so each
(length, window, poly, deriv) filter is built once as a matrix from scipy itself and applied by matmul.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.signal import savgol_filter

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
def savgol_matrix(n: int, window: int, poly: int, deriv: int = 0) -> np.ndarray:
    """(n, n) M with savgol_filter(x, min(window, n), poly, deriv, delta=0.1) == M @ x for x (n,)."""
    w = min(window, n)
    return savgol_filter(np.eye(n), w, poly, deriv=deriv, delta=DT, axis=0)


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
