"""Rotations of the block about the world z axis: quaternions (w, x, y, z), yaw, angle wrapping, distances.

The vectorised functions take arrays of any leading shape; the ``_scalar`` ones are the per-step path of
:class:`efold_lib.env.EfoldBlockEnv` (NumPy's per-call overhead on 4-element arrays costs more than the arithmetic),
written so that one value and a batch agree bit for bit.
"""

from __future__ import annotations

import math

import numpy as np


def z_quat(angle: float | np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation by ``angle`` rad about the world z axis (vectorised)."""
    half = 0.5 * np.asarray(angle, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def turn_about_z(quat: np.ndarray, angle: float | np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) turned by ``angle`` rad about the world z axis: ``z_quat(angle) * quat``
    (vectorised over the last axis of ``quat`` and broadcast against ``angle``)."""
    q = np.asarray(quat, dtype=np.float64)
    half = 0.5 * np.asarray(angle, dtype=np.float64)
    c, s = np.cos(half), np.sin(half)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w], axis=-1)


def quat_yaw(quat: np.ndarray) -> np.ndarray:
    """z angle (yaw, rad, in (-pi, pi]) of unit quaternions (w, x, y, z) (vectorised over the last axis)."""
    q = np.asarray(quat, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def rotation_distance(quat_a: np.ndarray, quat_b: np.ndarray) -> np.ndarray:
    """Angle (rad, in [0, pi]) of the rotation between unit quaternions: ``2 arccos(|<q_a, q_b>|)``.

    Equal for ``q`` and ``-q``. Inputs are ``(..., 4)`` and are normalised here.
    """
    a = np.asarray(quat_a, dtype=np.float64)
    b = np.asarray(quat_b, dtype=np.float64)
    # the sums in a fixed order, as in _distance_scalar, so one goal and a batch of them agree bit for bit
    a0, a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    b0, b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    na = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
    nb = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3)
    dot = np.abs(a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3) / (na * nb)
    return 2.0 * np.arccos(np.minimum(dot, 1.0))


def _distance_scalar(a: np.ndarray, b: np.ndarray) -> float:
    """:func:`rotation_distance` of two single quaternions with float math (the per-step path: NumPy's per-call
    overhead on 4-element arrays costs more than the arithmetic)."""
    a0, a1, a2, a3 = a.tolist()
    b0, b1, b2, b3 = b.tolist()
    na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
    nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3)
    dot = abs(a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3) / (na * nb)
    return 2.0 * float(np.arccos(min(dot, 1.0)))  # NumPy's arccos, as the batch path (math.acos can differ by an ulp)


def _tilt_scalar(q: np.ndarray) -> float:
    """Angle (rad, [0, pi]) between the body z axis of unit-ish quaternion ``q`` (w, x, y, z) and the world z axis."""
    n2 = float(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (n2 > 0.0 and math.isfinite(n2)):
        return 0.0
    c = 1.0 - 2.0 * float(q[1] * q[1] + q[2] * q[2]) / n2
    return math.acos(min(1.0, max(-1.0, c)))


def _yaw_scalar(q: np.ndarray) -> float:
    w, x, y, z = q.tolist()
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _wrap_scalar(x: float) -> float:
    return math.pi - (math.pi - x) % (2.0 * math.pi)


def wrap_angle(x: float | np.ndarray) -> np.ndarray:
    """Map angles (rad) to (-pi, pi]."""
    x = np.asarray(x, dtype=np.float64)
    return np.pi - np.mod(np.pi - x, 2.0 * np.pi)


def _quat_mul(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    w0, x0, y0, z0 = q
    w1, x1, y1, z1 = r
    return np.array(
        [
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        ]
    )


def world_z_rate(quat: np.ndarray, local_angular_velocity: np.ndarray) -> float:
    """The world-z component (rad/s) of an angular velocity given in the body frame of orientation ``quat``.

    MuJoCo's free joint holds the body's angular velocity in its own frame; the z row of the rotation matrix
    maps it to the world's. For a block lying flat on its bottom face the two z components are equal.
    """
    w, x, y, z = (float(v) for v in quat)
    n2 = w * w + x * x + y * y + z * z
    if not (n2 > 0.0 and math.isfinite(n2)):
        return 0.0
    wx, wy, wz = (float(v) for v in local_angular_velocity)
    s = 2.0 / n2
    return s * (x * z - w * y) * wx + s * (y * z + w * x) * wy + (1.0 - s * (x * x + y * y)) * wz
