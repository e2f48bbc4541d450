"""A synthetic 2D world for the SLAM tests: line segments and a numpy ray caster."""

from __future__ import annotations

import math

import numpy as np

from daslam.shared.messages import ScanGeometry


def box(x0, y0, x1, y1):
    return [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]


def room() -> np.ndarray:
    """A 10 x 8 m room with an asymmetric set of obstacles (segments x0 y0 x1 y1)."""
    segs = box(0, 0, 10, 8) + box(2, 2, 3, 2.6) + box(6.5, 5, 7.5, 6.5) + box(7.2, 1.0, 7.6, 2.8)
    segs += [(4.5, 8, 4.5, 6.8), (0, 4.5, 1.2, 4.5), (10, 3.5, 8.9, 3.5)]
    return np.array(segs, dtype=np.float64)


def geometry(beams: int = 360, range_max: float = 12.0) -> ScanGeometry:
    return ScanGeometry(-math.pi, 2 * math.pi / beams, 0.1, range_max, beams)


def cast(segs: np.ndarray, pose, geo: ScanGeometry, noise_sd: float = 0.0, rng=None) -> np.ndarray:
    """Ranges (float32) from ``pose``; no hit within range reads +inf."""
    x, y, th = pose
    ang = th + geo.angles()
    dx, dy = np.cos(ang)[:, None], np.sin(ang)[:, None]
    ax, ay, bx, by = (segs[:, i][None, :] for i in range(4))
    ex, ey = bx - ax, by - ay
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((ax - x) * ey - (ay - y) * ex) / den
        u = ((ax - x) * dy - (ay - y) * dx) / den
    ok = (np.abs(den) > 1e-12) & (t > 1e-9) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, np.inf).min(axis=1)
    if noise_sd > 0:
        rng = rng or np.random.default_rng(0)
        t = t + rng.normal(0, noise_sd, t.shape)
    t[t >= geo.range_max_m] = np.inf
    return t.astype(np.float32)
