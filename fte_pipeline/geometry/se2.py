"""SE(2) pose algebra. A pose is (..., 3) = x, y, heading (metres, radians)."""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wraps angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def rotate(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotates (..., 2) vectors counter-clockwise by ``angle`` (broadcast over leading axes)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def to_local(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Expresses global (..., 3) ``poses`` in the frame of the global pose ``origin`` (3,)."""
    poses = np.asarray(poses, dtype=np.float64)
    xy = rotate(poses[..., :2] - origin[:2], -origin[2])
    return np.concatenate([xy, wrap_angle(poses[..., 2:3] - origin[2])], axis=-1)


def to_global(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_local`: local (..., 3) poses in the frame ``origin`` to global."""
    poses = np.asarray(poses, dtype=np.float64)
    xy = rotate(poses[..., :2], origin[2]) + origin[:2]
    return np.concatenate([xy, wrap_angle(poses[..., 2:3] + origin[2])], axis=-1)


def points_to_local(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Expresses global (..., 2) points in the frame of the global pose ``origin``."""
    return rotate(np.asarray(points, dtype=np.float64)[..., :2] - origin[:2], -origin[2])


def vectors_to_local(vectors: np.ndarray, origin_heading: float) -> np.ndarray:
    """Rotates global (..., 2) free vectors (velocities) into a frame with heading ``origin_heading``."""
    return rotate(np.asarray(vectors, dtype=np.float64)[..., :2], -origin_heading)


def yaw_from_quaternion(qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray) -> np.ndarray:
    """Yaw (rotation about z) of (w, x, y, z) unit quaternions."""
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def yaw_pyquaternion(qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray) -> np.ndarray:
    """Yaw of (w, x, y, z) quaternions exactly as ``pyquaternion.Quaternion.yaw_pitch_roll[0]`` (NAVSIM, nuPlan).

    The quaternion is normalised first, then yaw = atan2(2 (w z - x y), 1 - 2 (y^2 + z^2)). Note the minus:
    it differs from :func:`yaw_from_quaternion` (the ZYX formula) when roll or pitch is non-zero.
    """
    q = np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (qw, qx, qy, qz))), axis=-1)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z))
