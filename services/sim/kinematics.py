"""Differential-drive kinematics and wheel odometry with motion-proportional noise."""

from __future__ import annotations

import math

import numpy as np


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def integrate(pose: tuple[float, float, float], v: float, w: float, dt: float) -> tuple[float, float, float]:
    """Exact unicycle motion for (v, w) held ``dt`` seconds (an arc, or a line when w = 0)."""
    x, y, th = pose
    if abs(w) < 1e-9:
        return (x + v * dt * math.cos(th), y + v * dt * math.sin(th), th)
    th2 = th + w * dt
    r = v / w
    return (x + r * (math.sin(th2) - math.sin(th)), y - r * (math.cos(th2) - math.cos(th)), wrap(th2))


def relative(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """Pose of ``b`` in the frame of ``a``."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    c, s = math.cos(a[2]), math.sin(a[2])
    return (c * dx + s * dy, -s * dx + c * dy, wrap(b[2] - a[2]))


def compose(a: tuple[float, float, float], d: tuple[float, float, float]) -> tuple[float, float, float]:
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * d[0] - s * d[1], a[1] + s * d[0] + c * d[1], wrap(a[2] + d[2]))


class Odometry:
    """Integrated wheel odometry: each true increment is corrupted with zero-mean Gaussian noise whose variance is
    proportional to the distance driven and the angle turned (so errors grow like sqrt(distance), whatever the
    control period)."""

    def __init__(self, trans_sd_m_per_sqrt_m: float, heading_sd_rad_per_sqrt_m: float,
                 heading_sd_rad_per_sqrt_rad: float):
        self.k_trans = trans_sd_m_per_sqrt_m
        self.k_head_m = heading_sd_rad_per_sqrt_m
        self.k_head_rad = heading_sd_rad_per_sqrt_rad
        self.pose = (0.0, 0.0, 0.0)

    def reset(self, pose: tuple[float, float, float]) -> None:
        self.pose = pose

    def update(self, before, after, rng: np.random.Generator) -> tuple[float, float, float]:
        dx, dy, dth = relative(before, after)
        dist = math.hypot(dx, dy)
        sd_trans = self.k_trans * math.sqrt(dist)
        sd_head = math.sqrt(self.k_head_m**2 * dist + self.k_head_rad**2 * abs(dth))
        e_trans, e_head = (float(e) for e in rng.normal(0.0, 1.0, 2))  # python floats: msgspec rejects np.float64
        scale = 1.0 + (sd_trans * e_trans / dist if dist > 1e-12 else 0.0)
        noisy = (dx * scale, dy * scale, wrap(dth + sd_head * e_head))
        self.pose = compose(self.pose, noisy)
        return self.pose
