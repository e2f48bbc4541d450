"""SE(2) helpers on plain ``(x, y, theta)`` tuples and ``(N, 3)`` arrays (no GTSAM needed).

Conventions: a pose ``a`` maps points of its own frame into the parent frame, ``compose(a, b)`` is ``a * b`` and
``between(a, b)`` is ``inv(a) * b`` (the motion from ``a`` to ``b`` expressed in the frame of ``a``).
"""

from __future__ import annotations

import math

import numpy as np

Pose = tuple[float, float, float]


def wrap(a: float | np.ndarray) -> float | np.ndarray:
    """Angle(s) wrapped into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def compose(a: Pose, b: Pose) -> Pose:
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2]))


def inverse(a: Pose) -> Pose:
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap(-a[2]))


def between(a: Pose, b: Pose) -> Pose:
    """``inv(a) * b``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (c * dx + s * dy, -s * dx + c * dy, wrap(b[2] - a[2]))


def transform_points(pose: Pose, pts: np.ndarray) -> np.ndarray:
    """Points ``(N, 2)`` of the frame ``pose`` into its parent frame."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    out = np.empty_like(pts, dtype=np.float64)
    out[:, 0] = pose[0] + c * pts[:, 0] - s * pts[:, 1]
    out[:, 1] = pose[1] + s * pts[:, 0] + c * pts[:, 1]
    return out


def to_matrix(p: Pose) -> np.ndarray:
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])


def from_matrix(m: np.ndarray) -> Pose:
    return (float(m[0, 2]), float(m[1, 2]), float(math.atan2(m[1, 0], m[0, 0])))


def adjoint(p: Pose) -> np.ndarray:
    """Adjoint of SE(2) for tangent vectors ordered (x, y, theta): ``Ad(p) xi`` moves a body-frame twist of ``p``'s
    child frame into ``p``'s parent frame (GTSAM's ``Pose2.AdjointMap``)."""
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([[c, -s, p[1]], [s, c, -p[0]], [0.0, 0.0, 1.0]])


def rotate_cov(cov: np.ndarray, theta: float) -> np.ndarray:
    """Body-frame (x, y, theta) covariance of a pose with heading ``theta`` expressed in world axes."""
    c, s = math.cos(theta), math.sin(theta)
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return r @ cov @ r.T


def quat_z(theta: float) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation about z."""
    return (0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0))


def yaw_from_quat(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def interpolate(a: Pose, b: Pose, f: float) -> Pose:
    """Pose at fraction ``f`` from ``a`` to ``b`` (linear in x, y and in the wrapped heading difference)."""
    return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), wrap(a[2] + f * wrap(b[2] - a[2])))
