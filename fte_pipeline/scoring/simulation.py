"""Trajectory -> simulated ego states: 10 Hz interpolation, batched LQR tracker, kinematic bicycle.

A re-implementation of NAVSIM's ``PDMSimulator`` (nuPlan LQR constants), vectorised over K rollouts.
All poses are rear-axle poses in the ego t0 frame. States are (K, 41, 11) arrays in
``StateIndex`` layout: x, y, heading, vx, vy, ax, ay, steering angle, steering rate, yaw rate, yaw accel.
"""

from __future__ import annotations

import functools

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
Q_LATERAL = (1.0, 10.0, 0.0)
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
    """(m-2, m) first differences of the m-1 derivatives (zero column for the initial value)."""
    band = np.zeros((m - 2, m - 1))
    idx = np.arange(m - 2)
    band[idx, idx] = -1.0
    band[idx, idx + 1] = 1.0
    return np.concatenate([np.zeros((m - 2, 1)), band], axis=1)


def fit_profiles(reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and curvature profiles (K, 40) fitted to (K, 41, 3) reference poses (nuPlan LQR)."""
    d = np.diff(reference[..., :2], axis=1)
    psi = reference[:, :-1, 2]
    proj = np.cos(psi) * d[..., 0] + np.sin(psi) * d[..., 1]
    velocity = proj @ _velocity_fit_operator(reference.shape[1] - 1).T
    dpsi = wrap_angle(np.diff(reference[..., 2], axis=1))
    m = dpsi.shape[1]
    lower = _integration_matrix(m)
    a = velocity[:, :, None] * DT * lower[None]  # (K, m, m): dpsi_i = v_i dt kappa_i
    penalty = np.full(m, CURVATURE_RATE_PENALTY)
    penalty[0] = INITIAL_CURVATURE_PENALTY
    normal = np.einsum("kij,kil->kjl", a, a) + np.diag(penalty)[None]
    rhs = np.einsum("kij,ki->kj", a, dpsi)
    coef = np.linalg.solve(normal, rhs[..., None])[..., 0]
    curvature = coef @ lower.T
    return velocity, curvature


def simulate(reference: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Tracks (K, 41, 3) reference poses from the (11,) start state; returns (K, 41, 11) states."""
    k, n_ref, _ = reference.shape
    m = n_ref - 1
    velocity, curvature = fit_profiles(reference)
    horizon = np.arange(TRACKING_HORIZON)
    ref_idx = np.minimum(np.arange(m) + TRACKING_HORIZON, m - 1)
    v_ref_all = velocity[:, ref_idx]  # (K, m)
    win_idx = np.minimum(np.arange(m)[:, None] + horizon[None, :], m - 1)
    kappa_all = curvature[:, win_idx]  # (K, m, N)
    cos_r, sin_r = np.cos(reference[..., 2]), np.sin(reference[..., 2])

    states = np.zeros((k, n_ref, NUM_STATE))
    states[:, 0] = start
    x = np.full(k, start[X])
    y = np.full(k, start[Y])
    psi = np.full(k, start[HEADING])
    v = np.full(k, start[VX])
    a = np.full(k, start[AX])
    delta = np.full(k, start[STEERING])
    omega = np.full(k, start[YAW_RATE])

    gain_lon = Q_LONGITUDINAL / (Q_LONGITUDINAL + R_LONGITUDINAL)  # B = N*dt = 1
    q0, q1, _ = Q_LATERAL
    hdt = horizon * DT
    inv_l = 1.0 / WHEEL_BASE
    w_b1 = (horizon * DT * DT * inv_l)  # d(e_psi)/du contribution weights of v_j
    accel_lag = DT / (DT + ACCEL_TIME_CONSTANT)
    steer_lag = DT / (DT + STEERING_TIME_CONSTANT)
    for c in range(m):
        v_ref = v_ref_all[:, c]
        # Lateral errors w.r.t. the reference pose at the current index.
        dx, dy = x - reference[:, c, 0], y - reference[:, c, 1]
        e_lat = -dx * sin_r[:, c] + dy * cos_r[:, c]
        e_psi = wrap_angle(psi - reference[:, c, 2])
        stopping = (v_ref <= STOPPING_VELOCITY) & (v <= STOPPING_VELOCITY)
        a_cmd = np.where(stopping, -STOPPING_GAIN * (v - v_ref), -gain_lon * (v - v_ref))
        # Closed form of the 10 composed affine lateral steps (see docs/scoring.md).
        vk = v[:, None] + a_cmd[:, None] * hdt[None, :]  # (K, N)
        ck = vk * DT * (delta[:, None] * inv_l - kappa_all[:, c])
        sk = np.cumsum(ck, axis=1) - ck  # exclusive prefix sums: e_psi_k - e_psi_0 (u = 0)
        sum_v = vk.sum(axis=1)
        e_lat_n = e_lat + e_psi * DT * sum_v + DT * np.einsum("kn,kn->k", vk, sk)
        e_psi_n = wrap_angle(e_psi + ck.sum(axis=1))
        bk = vk * w_b1
        sb = np.cumsum(bk, axis=1) - bk
        b_psi = bk.sum(axis=1)
        b_lat = DT * np.einsum("kn,kn->k", vk, sb)
        u = -(q0 * b_lat * e_lat_n + q1 * b_psi * e_psi_n) / (q0 * b_lat * b_lat + q1 * b_psi * b_psi + R_LATERAL)
        u = np.where(stopping, 0.0, u)
        # Kinematic bicycle propagation (derivatives from the old state).
        a_new = a + accel_lag * (a_cmd - a)
        steer_rate = steer_lag * u  # ((delta + dt u) - delta) * lag / dt
        x = x + v * np.cos(psi) * DT
        y = y + v * np.sin(psi) * DT
        psi = wrap_angle(psi + v * np.tan(delta) * inv_l * DT)
        v = v + a_new * DT
        delta = np.clip(delta + steer_rate * DT, -MAX_STEERING, MAX_STEERING)
        omega_new = v * np.tan(delta) * inv_l
        st = states[:, c + 1]
        st[:, X], st[:, Y], st[:, HEADING], st[:, VX] = x, y, psi, v
        st[:, AX], st[:, STEERING], st[:, STEERING_RATE] = a_new, delta, steer_rate
        st[:, YAW_RATE], st[:, YAW_ACCEL] = omega_new, (omega_new - omega) / DT
        a, omega = a_new, omega_new
    return states


def simulate_poses(poses: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(K, 8, 3) poses at 0.5 s -> (K, 41, 11) simulated states from the (11,) start state."""
    return simulate(interpolate_poses(poses, start[:3]), start)
