"""2D LiDAR ray casting on the map's solid cells (exact distances to cell boundaries, numba-compiled).

The walls pybullet collides with are the same cells merged into boxes, so this caster and pybullet's own
``rayTestBatch`` agree to float precision (tests/test_sim_lidar.py checks it); the caster costs a fraction of it.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, fastmath=False)
def _cast(solid, res, ox, oy, px, py, angles, max_range, out):
    """Amanatides-Woo DDA over the grid; ``out[i]`` = distance to the first solid cell along beam ``i`` or inf."""
    h, w = solid.shape
    fx = (px - ox) / res
    fy = (py - oy) / res
    for i in range(angles.shape[0]):
        dx = math.cos(angles[i])
        dy = math.sin(angles[i])
        cx = int(math.floor(fx))
        cy = int(math.floor(fy))
        if cx < 0 or cy < 0 or cx >= w or cy >= h or solid[cy, cx]:
            out[i] = 0.0
            continue
        step_x = 1 if dx > 0 else -1
        step_y = 1 if dy > 0 else -1
        # parametric distance (in cells) to the next vertical / horizontal cell boundary
        if dx != 0.0:
            t_max_x = ((cx + (1 if dx > 0 else 0)) - fx) / dx
            t_dx = abs(1.0 / dx)
        else:
            t_max_x = np.inf
            t_dx = np.inf
        if dy != 0.0:
            t_max_y = ((cy + (1 if dy > 0 else 0)) - fy) / dy
            t_dy = abs(1.0 / dy)
        else:
            t_max_y = np.inf
            t_dy = np.inf
        limit = max_range / res
        dist = np.inf
        while True:
            if t_max_x < t_max_y:
                t = t_max_x
                cx += step_x
                t_max_x += t_dx
            else:
                t = t_max_y
                cy += step_y
                t_max_y += t_dy
            if t > limit:
                break
            if cx < 0 or cy < 0 or cx >= w or cy >= h or solid[cy, cx]:
                # outside the map counts as solid: beams never escape the world
                dist = t * res
                break
        out[i] = dist


class Lidar:
    """A planar LiDAR over a boolean ``solid`` grid (row 0 = bottom) placed at ``origin`` with cell size ``res``."""

    def __init__(self, beams: int, range_min_m: float, range_max_m: float, noise_sd_m: float):
        self.beams = beams
        self.range_min_m, self.range_max_m, self.noise_sd_m = range_min_m, range_max_m, noise_sd_m
        self.angle_increment_rad = 2.0 * math.pi / beams
        self.offsets = self.angle_increment_rad * np.arange(beams, dtype=np.float64)
        self._angles = np.empty(beams, dtype=np.float64)
        self._true = np.empty(beams, dtype=np.float64)
        self._out = np.empty(beams, dtype=np.float32)

    def true_ranges(self, solid: np.ndarray, res: float, origin: tuple[float, float], pose) -> np.ndarray:
        """Noise-free distances to the first solid cell, ``inf`` beyond max range (a view reused per call)."""
        x, y, theta = pose
        np.add(self.offsets, theta, out=self._angles)
        _cast(solid, res, origin[0], origin[1], x, y, self._angles, self.range_max_m, self._true)
        return self._true

    def scan(self, solid, res, origin, pose, rng: np.random.Generator) -> np.ndarray:
        """A noisy scan (float32 view reused per call): beyond ``range_max`` reads ``+inf``; noise is clipped so a
        reading never falls below ``range_min`` nor above ``range_max``."""
        true = self.true_ranges(solid, res, origin, pose)
        noisy = true + rng.normal(0.0, self.noise_sd_m, self.beams) if self.noise_sd_m > 0 else true.copy()
        np.clip(noisy, self.range_min_m, self.range_max_m, out=noisy)
        noisy[~np.isfinite(true)] = np.inf
        self._out[:] = noisy
        return self._out
