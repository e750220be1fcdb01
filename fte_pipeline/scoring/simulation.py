"""Trajectory -> simulated ego states: 10 Hz interpolation, batched LQR tracker, kinematic bicycle.

A re-implementation of NAVSIM's ``PDMSimulator`` (nuPlan LQR constants), vectorised over K rollouts.
All poses are rear-axle poses in the ego t0 frame. States are (K, 41, 11) arrays in
``StateIndex`` layout: x, y, heading, vx, vy, ax, ay, steering angle, steering rate, yaw rate, yaw accel.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

from fte_pipeline.geometry.se2 import wrap_angle
from fte_pipeline.scoring.ego_geometry import WHEEL_BASE
from fte_pipeline.scene.datatypes import Scene

X, Y, HEADING, VX, VY, AX, AY, STEERING, STEERING_RATE, YAW_RATE, YAW_ACCEL = range(11)
NUM_STATE = 11

DT = 0.1
NUM_STEPS = 40  # 41 states
KNOT_STRIDE = 5  # 0.5 s knots on the 0.1 s grid

# nuPlan LQRTracker / BatchLQRTracker constants.
Q_LONGITUDINAL = 10.0
R_LONGITUDINAL = 1.0
Q_LATERAL = np.array([1.0, 10.0, 0.0])
R_LATERAL = 1.0
TRACKING_HORIZON = 10
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOPPING_GAIN = 0.5
STOPPING_VELOCITY = 0.2
# Kinematic bicycle constants.
MAX_STEERING = np.pi / 3
ACCEL_TIME_CONSTANT = 0.2
STEERING_TIME_CONSTANT = 0.05


def initial_state(scene: Scene) -> np.ndarray:
    """(11,) ego state at t0: pose (0, 0, 0), logged rear-axle velocity/acceleration, zero steering/yaw."""
    state = np.zeros(NUM_STATE)
    state[VX : VY + 1] = scene.ego.velocity
    state[AX : AY + 1] = scene.ego.acceleration
    return state


def interpolate_poses(poses: np.ndarray, start_pose: np.ndarray | None = None) -> np.ndarray:
    """Linear interpolation of [start pose + (K, 8, 3) poses at 0.5 s] to (K, 41, 3) at 0.1 s.

    Heading is unwrapped over the 9 knots before interpolation and wrapped to [-pi, pi) after.
    """
    poses = np.asarray(poses, dtype=np.float64)
    k = poses.shape[0]
    start = np.zeros(3) if start_pose is None else np.asarray(start_pose, dtype=np.float64)
    knots = np.concatenate([np.broadcast_to(start, (k, 1, 3)), poses], axis=1)  # (K, 9, 3)
    knots = knots.copy()
    knots[..., 2] = np.unwrap(knots[..., 2], axis=1)
    frac = (np.arange(KNOT_STRIDE) / KNOT_STRIDE)[None, :, None]
    lo, hi = knots[:, :-1], knots[:, 1:]
    inner = lo[:, :, None, :] + (hi - lo)[:, :, None, :] * frac  # (K, 8, 5, 3)
    out = np.concatenate([inner.reshape(k, 8 * KNOT_STRIDE, 3), knots[:, -1:, :]], axis=1)
    out[..., 2] = wrap_angle(out[..., 2])
    return out


@functools.lru_cache(maxsize=None)
def _velocity_fit_operator(m: int = NUM_STEPS) -> np.ndarray:
    """(m, m) map from per-step projected displacements to the fitted velocity profile v_0..v_{m-1}.

    The regularised least squares of nuPlan's velocity fit has a heading-independent normal matrix
    (cos^2 + sin^2 = 1): A^T A = dt^2 L^T L, A^T y = dt L^T (cos psi_i dx_i + sin psi_i dy_i).
    """
    lower = _integration_matrix(m)
    rmat = _difference_regulariser(m)
    normal = DT * DT * lower.T @ lower + JERK_PENALTY * rmat.T @ rmat
    return lower @ np.linalg.pinv(normal) @ (DT * lower.T)


@functools.lru_cache(maxsize=None)
def _integration_matrix(m: int) -> np.ndarray:
    """(m, m) L with profile_i = x_0 + dt * sum_{k<i} x_{1+k}."""
    lower = np.zeros((m, m))
    lower[:, 0] = 1.0
    for i in range(1, m):
        lower[i, 1 : 1 + i] = DT
    return lower


@functools.lru_cache(maxsize=None)
def _difference_regulariser(m: int) -> np.ndarray:
    """(m-2, m) regulariser R of the velocity fit, exactly as NAVSIM's ``_make_banded_difference_matrix``
    applies it (pdm-score spec §2.3): a zero column for v0, then -1 on the diagonal of the m-1
    accelerations' first m-2 columns and a single +1 at (m-3, m-1). The penalty 1e-4 |R x|^2 is thus a
    ridge on a_0..a_{m-4} plus one first difference (a_{m-2} - a_{m-3}), not the textbook jerk penalty
    its docstring describes (NAVSIM's second band assignment overwrites the +1 band); leaderboard
    numbers come from this form.
    """
    idx = np.arange(m - 2)
    rmat = np.zeros((m - 2, m))
    rmat[idx, 1 + idx] = -1.0
    rmat[m - 3, m - 1] = 1.0
    return rmat


@numba.njit(cache=True)
def _curvature_fit(velocity: np.ndarray, dpsi: np.ndarray) -> np.ndarray:
    """(K, m) curvature profiles: nuPlan's regularised least squares, solved in profile space.

    With z = the curvature profile (z_0 = kappa_0, z_i - z_{i-1} = dt * kappa_dot_{i-1}) the normal
    equations are tridiagonal: (diag((v dt)^2) + 1e-10 e0 e0^T + (1e-2 / dt^2) D^T D) z = v dt * dpsi,
    solved per rollout with the Thomas algorithm (SPD, no pivoting needed).
    """
    k, m = dpsi.shape
    w = CURVATURE_RATE_PENALTY / (DT * DT)
    out = np.empty((k, m))
    cp = np.empty(m)
    dp = np.empty(m)
    for r in range(k):
        for i in range(m):
            a = velocity[r, i] * DT
            diag = a * a + w * (1.0 if (i == 0 or i == m - 1) else 2.0)
            if i == 0:
                diag += INITIAL_CURVATURE_PENALTY
            rhs = a * dpsi[r, i]
            if i == 0:
                cp[i] = -w / diag
                dp[i] = rhs / diag
            else:
                den = diag + w * cp[i - 1]
                cp[i] = -w / den
                dp[i] = (rhs + w * dp[i - 1]) / den
        out[r, m - 1] = dp[m - 1]
        for i in range(m - 2, -1, -1):
            out[r, i] = dp[i] - cp[i] * out[r, i + 1]
    return out


def fit_profiles(reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and curvature profiles (K, 40) fitted to (K, 41, 3) reference poses (nuPlan LQR)."""
    d = np.diff(reference[..., :2], axis=1)
    psi = reference[:, :-1, 2]
    proj = np.cos(psi) * d[..., 0] + np.sin(psi) * d[..., 1]
    velocity = proj @ _velocity_fit_operator(reference.shape[1] - 1).T
    dpsi = wrap_angle(np.diff(reference[..., 2], axis=1))
    return velocity, _curvature_fit(np.ascontiguousarray(velocity), np.ascontiguousarray(dpsi))


_TWO_PI = 2.0 * np.pi


@numba.njit(cache=True)
def _hypot(x: float, y: float) -> float:
    """``math.hypot(x, y)``, bit for bit: hypot(x, +-0) is |x| (C99 Annex F.9.4.3), so a zero y (the simulated
    states' lateral velocity and acceleration) skips the ~12 ns libm call."""
    if y == 0.0 and x == x:
        return abs(x)
    return math.hypot(x, y)


@numba.njit(cache=True)
def _wrap(a: float) -> float:
    """``(a + pi) % (2 pi) - pi`` (Python's float modulo), bit for bit: when a + pi is already in [0, 2 pi) the
    modulo returns it unchanged (fmod is exact there), so only the other values pay for the ~20 ns fmod."""
    x = a + np.pi
    if 0.0 <= x < _TWO_PI:
        return x - np.pi
    return x % _TWO_PI - np.pi


@numba.njit(cache=True, inline="always")
def _interp(x, xp, fp) -> float:
    """``numpy.interp`` at one point, operation by operation (xp non-decreasing; NaN stays NaN, the end values
    outside [xp[0], xp[-1]]): the last knot at or below x by bisection, as numpy finds it."""
    n = xp.shape[0]
    if x != x:
        return x
    if x < xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    lo, hi = 0, n - 1  # invariant: xp[lo] <= x < xp[hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    if xp[lo] == x:
        return fp[lo]
    slope = (fp[lo + 1] - fp[lo]) / (xp[lo + 1] - xp[lo])
    y = slope * (x - xp[lo]) + fp[lo]
    if y != y:  # NaN in one direction: numpy tries the other
        y = slope * (x - xp[lo + 1]) + fp[lo + 1]
        if y != y and fp[lo] == fp[lo + 1]:
            y = fp[lo]
    return y


@numba.njit(cache=True, inline="always")
def _unwrap_correction(dd: float) -> float:
    """``numpy.unwrap``'s correction (period 2 pi, discontinuity pi) of one heading difference ``dd``, rad,
    operation by operation: add the running sum of these to each later heading."""
    ddmod = _wrap(dd)
    if ddmod == -np.pi and dd > 0:
        ddmod = np.pi
    return 0.0 if abs(dd) < np.pi else ddmod - dd


@numba.njit(cache=True)
def _track(reference, velocity, curvature, start, states):
    """LQR tracker + kinematic bicycle, in place into states (K, 41, 11); closed-form lateral LQR."""
    k, n_ref = reference.shape[0], reference.shape[1]
    cos_ref, sin_ref = np.empty((k, n_ref - 1)), np.empty((k, n_ref - 1))
    for r in range(k):
        for c in range(n_ref - 1):
            cos_ref[r, c], sin_ref[r, c] = np.cos(reference[r, c, 2]), np.sin(reference[r, c, 2])
    _track_trig(reference, velocity, curvature, start, cos_ref, sin_ref, states, np.empty((k, n_ref)),
                np.empty((k, n_ref)))


@numba.njit(cache=True)
def _track_trig(reference, velocity, curvature, start, cos_ref, sin_ref, states, cos_psi, sin_psi):
    """:func:`_track` given the reference headings' cosines / sines (K, 40); also writes those of the simulated
    headings, (K, 41) ``cos_psi`` / ``sin_psi`` (the same libm values the tracker steps with, reused by the ego
    boxes). Each transcendental is evaluated once: tan(steering) carries from one step to the next."""
    k, n_ref = reference.shape[0], reference.shape[1]
    m = n_ref - 1
    n = TRACKING_HORIZON
    inv_l = 1.0 / WHEEL_BASE
    gain_lon = Q_LONGITUDINAL / (Q_LONGITUDINAL + R_LONGITUDINAL)  # B = N * dt = 1
    q0, q1 = Q_LATERAL[0], Q_LATERAL[1]
    accel_lag = DT / (DT + ACCEL_TIME_CONSTANT)
    steer_lag = DT / (DT + STEERING_TIME_CONSTANT)
    vk = np.empty(n)
    for r in range(k):
        for j in range(11):
            states[r, 0, j] = start[j]
        x, y, psi = start[X], start[Y], start[HEADING]
        v, a, delta, omega = start[VX], start[AX], start[STEERING], start[YAW_RATE]
        tan_delta = np.tan(delta)
        for c in range(m):
            cp, sp = np.cos(psi), np.sin(psi)
            cos_psi[r, c], sin_psi[r, c] = cp, sp
            ridx = min(c + n, m - 1)
            v_ref = velocity[r, ridx]
            xr, yr = reference[r, c, 0], reference[r, c, 1]
            e_lat = -(x - xr) * sin_ref[r, c] + (y - yr) * cos_ref[r, c]
            e_psi = _wrap(psi - reference[r, c, 2])
            if v_ref <= STOPPING_VELOCITY and v <= STOPPING_VELOCITY:
                a_cmd = -STOPPING_GAIN * (v - v_ref)
                u = 0.0
            else:
                a_cmd = -gain_lon * (v - v_ref)
                # Compose the 10 affine steps x_{j+1} = M_j x_j + B u + g_j in closed form:
                # e_psi_j - e_psi_0 = sum_{i<j} c_i, e_lat_N = e_lat_0 + dt sum_j v_j e_psi_j (u = 0),
                # and the same sums of the steering-rate response for B.
                s_c = 0.0
                s_b = 0.0
                lat_c = 0.0
                lat_b = 0.0
                for j in range(n):
                    vk[j] = v + a_cmd * j * DT
                for j in range(n):
                    kap = curvature[r, min(c + j, m - 1)]
                    lat_c += DT * vk[j] * s_c
                    lat_b += DT * vk[j] * s_b
                    s_c += vk[j] * DT * (delta * inv_l - kap)
                    s_b += vk[j] * j * DT * DT * inv_l
                e_lat_n = e_lat + lat_c
                sum_v = 0.0
                for j in range(n):
                    sum_v += vk[j]
                e_lat_n += e_psi * DT * sum_v
                e_psi_n = _wrap(e_psi + s_c)
                u = -(q0 * lat_b * e_lat_n + q1 * s_b * e_psi_n) / (q0 * lat_b * lat_b + q1 * s_b * s_b + R_LATERAL)
            a_new = a + accel_lag * (a_cmd - a)
            steer_rate = steer_lag * u
            x_new = x + v * cp * DT
            y_new = y + v * sp * DT
            psi = _wrap(psi + v * tan_delta * inv_l * DT)
            x, y = x_new, y_new
            v = v + a_new * DT
            delta = min(max(delta + steer_rate * DT, -MAX_STEERING), MAX_STEERING)
            tan_delta = np.tan(delta)
            omega_new = v * tan_delta * inv_l
            st = states[r, c + 1]
            st[X], st[Y], st[HEADING], st[VX], st[VY] = x, y, psi, v, 0.0
            st[AX], st[AY], st[STEERING], st[STEERING_RATE] = a_new, 0.0, delta, steer_rate
            st[YAW_RATE], st[YAW_ACCEL] = omega_new, (omega_new - omega) / DT
            a, omega = a_new, omega_new
        cos_psi[r, m], sin_psi[r, m] = np.cos(psi), np.sin(psi)


def simulate(reference: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Tracks (K, 41, 3) reference poses from the (11,) start state; returns (K, 41, 11) states."""
    reference = np.ascontiguousarray(reference, dtype=np.float64)
    velocity, curvature = fit_profiles(reference)
    states = np.empty(reference.shape[:2] + (NUM_STATE,))
    _track(reference, velocity, curvature, np.asarray(start, dtype=np.float64), states)
    return states


def simulate_poses(poses: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(K, 8, 3) poses at 0.5 s -> (K, 41, 11) simulated states from the (11,) start state."""
    return simulate(interpolate_poses(poses, start[:3]), start)
