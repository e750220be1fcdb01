"""Velocities and accelerations from logged positions on the uniform 10 Hz recording grid.

Shared by every source adapter. Agent velocities are masked central differences; the ego's
velocity and acceleration are Savitzky-Golay derivatives (a local cubic fit over about 1 s),
because plain second differences of logged poses amplify localisation noise into spikes of
several m/s^2 (nuScenes' interpolated ego poses show 7 m/s^2 jumps) that the PDM score's
history comfort would then reject.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter

from fte_pipeline.geometry.se2 import vectors_to_local
from fte_pipeline.scene.datatypes import AGENT_DT

#: Savitzky-Golay window (steps at 10 Hz) and polynomial order of the ego derivatives.
EGO_SMOOTHING_WINDOW = 11
EGO_SMOOTHING_ORDER = 3


def masked_derivative(values: np.ndarray, valid: np.ndarray, dt: float = AGENT_DT) -> np.ndarray:
    """(..., T, D) time derivative of (..., T, D) ``values``, using only valid neighbours.

    Central difference where both neighbours are valid, one-sided where one is, 0 where none is
    (and at invalid steps).
    """
    seg = (values[..., 1:, :] - values[..., :-1, :]) / dt
    ok = (valid[..., 1:] & valid[..., :-1])[..., None]
    seg = np.where(ok, seg, 0.0)
    total = np.zeros(values.shape, dtype=np.float64)
    count = np.zeros(values.shape[:-1] + (1,))
    total[..., 1:, :] += seg
    count[..., 1:, :] += ok
    total[..., :-1, :] += seg
    count[..., :-1, :] += ok
    out = np.divide(total, count, out=np.zeros_like(total), where=count > 0)
    return np.where(valid[..., None], out, 0.0)


def ego_dynamics(poses: np.ndarray, dt: float = AGENT_DT) -> tuple[np.ndarray, np.ndarray]:
    """(T, 2) body-frame velocity (m/s) and acceleration (m/s^2) of (T, 3) global rear-axle poses.

    Savitzky-Golay first and second derivatives of x and y (window ``EGO_SMOOTHING_WINDOW``, order
    ``EGO_SMOOTHING_ORDER``, shortened for short logs), rotated into the body frame of each step.
    Non-finite poses are bridged linearly for the fit and come back as NaN rows.
    """
    poses = np.asarray(poses, dtype=np.float64)
    ok = np.isfinite(poses).all(axis=1)
    n = len(poses)
    if ok.sum() < 2:
        nan = np.full((n, 2), np.nan)
        return nan, nan.copy()
    t = np.arange(n)
    xy = np.stack([np.interp(t, t[ok], poses[ok, i]) for i in (0, 1)], axis=1)
    window = min(EGO_SMOOTHING_WINDOW, n if n % 2 else n - 1)
    if window > EGO_SMOOTHING_ORDER:
        vel = savgol_filter(xy, window, EGO_SMOOTHING_ORDER, deriv=1, delta=dt, axis=0, mode="interp")
        acc = savgol_filter(xy, window, EGO_SMOOTHING_ORDER, deriv=2, delta=dt, axis=0, mode="interp")
    else:
        always = np.ones(n, dtype=bool)
        vel = masked_derivative(xy, always, dt)
        acc = masked_derivative(vel, always, dt)
    heading = np.where(ok, poses[:, 2], 0.0)
    nan = ~ok[:, None]
    return np.where(nan, np.nan, vectors_to_local(vel, heading)), np.where(nan, np.nan, vectors_to_local(acc, heading))
