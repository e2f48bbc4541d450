"""Occupancy grid in clamped log-odds, ray traced with numba.

Cell (row 0, col 0) is the bottom-left cell with its corner at the origin (ROS OccupancyGrid / :class:`GridInfo`).
Per scan each cell is updated at most once: a cell holding a hit gets the hit update (even when another beam of the
same scan passes through it), every other cell a beam crosses gets the miss update. Log-odds are clamped after every
update. A cell is *known* once any update touched it.

A grid made with a :class:`GridInfo` keeps that placement (beams leaving it are clipped); otherwise it grows: when a
scan reaches within ``margin`` of an edge the arrays are re-allocated with ``margin`` to spare on that side, keeping
the cells aligned.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from daslam.shared.messages import GridInfo


@numba.njit(cache=True, nogil=True)
def _integrate(logodds, known, stamp, scan_id, ox, oy, res, px, py, pth, hits, frees, l_hit, l_miss, l_min, l_max):
    """Ray trace one scan taken at pose (px, py, pth): ``hits`` and ``frees`` are (N, 2) sensor-frame end points;
    a hit's end cell is occupied, a free end (no-return beam clipped to a length) only clears."""
    h, w = logodds.shape
    c = math.cos(pth)
    s = math.sin(pth)
    u0 = (px - ox) / res
    v0 = (py - oy) / res
    # hits first so that a crossing beam of the same scan cannot clear them
    for n in range(hits.shape[0]):
        ex = px + c * hits[n, 0] - s * hits[n, 1]
        ey = py + s * hits[n, 0] + c * hits[n, 1]
        cu = int(math.floor((ex - ox) / res))
        cv = int(math.floor((ey - oy) / res))
        if 0 <= cu < w and 0 <= cv < h and stamp[cv, cu] != scan_id:
            stamp[cv, cu] = scan_id
            val = logodds[cv, cu] + l_hit
            logodds[cv, cu] = min(max(val, l_min), l_max)
            known[cv, cu] = True
    for which in range(2):
        pts = hits if which == 0 else frees
        for n in range(pts.shape[0]):
            ex = px + c * pts[n, 0] - s * pts[n, 1]
            ey = py + s * pts[n, 0] + c * pts[n, 1]
            u1 = (ex - ox) / res
            v1 = (ey - oy) / res
            # Amanatides-Woo traversal from (u0, v0) to (u1, v1), end cell excluded
            cu = int(math.floor(u0))
            cv = int(math.floor(v0))
            eu = int(math.floor(u1))
            ev = int(math.floor(v1))
            du = u1 - u0
            dv = v1 - v0
            su = 1 if du > 0 else -1
            sv = 1 if dv > 0 else -1
            tdu = abs(1.0 / du) if du != 0 else 1e30
            tdv = abs(1.0 / dv) if dv != 0 else 1e30
            if du > 0:
                tmu = (cu + 1 - u0) * tdu
            elif du < 0:
                tmu = (u0 - cu) * tdu
            else:
                tmu = 1e30
            if dv > 0:
                tmv = (cv + 1 - v0) * tdv
            elif dv < 0:
                tmv = (v0 - cv) * tdv
            else:
                tmv = 1e30
            steps = abs(eu - cu) + abs(ev - cv)
            for _ in range(steps + 1):
                if cu == eu and cv == ev:
                    break
                if 0 <= cu < w and 0 <= cv < h and stamp[cv, cu] != scan_id:
                    stamp[cv, cu] = scan_id
                    val = logodds[cv, cu] + l_miss
                    logodds[cv, cu] = min(max(val, l_min), l_max)
                    known[cv, cu] = True
                if tmu < tmv:
                    tmu += tdu
                    cu += su
                else:
                    tmv += tdv
                    cv += sv
            if which == 1 and 0 <= eu < w and 0 <= ev < h and stamp[ev, eu] != scan_id:
                stamp[ev, eu] = scan_id
                val = logodds[ev, eu] + l_miss
                logodds[ev, eu] = min(max(val, l_min), l_max)
                known[ev, eu] = True


class OccupancyGrid:
    def __init__(
        self,
        resolution_m: float,
        info: GridInfo | None = None,
        center: tuple[float, float] = (0.0, 0.0),
        initial_half_size_m: float = 10.0,
        margin_m: float = 10.0,
        l_hit: float = 0.85,
        l_miss: float = -0.4,
        l_min: float = -2.0,
        l_max: float = 3.5,
    ):
        self.fixed = info is not None
        self.margin_m = margin_m
        self.l_hit, self.l_miss, self.l_min, self.l_max = l_hit, l_miss, l_min, l_max
        if info is not None:
            self.res = float(info.resolution_m)
            self.ox, self.oy = float(info.origin_x_m), float(info.origin_y_m)
            w, h = int(info.width), int(info.height)
        else:
            self.res = float(resolution_m)
            n = int(math.ceil(2 * initial_half_size_m / self.res))
            self.ox = math.floor((center[0] - initial_half_size_m) / self.res) * self.res
            self.oy = math.floor((center[1] - initial_half_size_m) / self.res) * self.res
            w = h = n
        self._alloc(w, h)
        self._scan_id = 0

    def _alloc(self, w: int, h: int) -> None:
        self.logodds = np.zeros((h, w), dtype=np.float32)
        self.known = np.zeros((h, w), dtype=np.bool_)
        self.stamp = np.zeros((h, w), dtype=np.int32)

    @property
    def shape(self) -> tuple[int, int]:
        return self.logodds.shape

    def info(self) -> GridInfo:
        h, w = self.logodds.shape
        return GridInfo(width=w, height=h, resolution_m=self.res, origin_x_m=self.ox, origin_y_m=self.oy)

    def clear(self) -> None:
        self.logodds[:] = 0.0
        self.known[:] = False
        self.stamp[:] = 0
        self._scan_id = 0

    def blank_copy(self) -> "OccupancyGrid":
        """An empty grid with this one's placement and settings (a growing one keeps growing)."""
        g = OccupancyGrid.__new__(OccupancyGrid)
        g.fixed, g.margin_m = self.fixed, self.margin_m
        g.l_hit, g.l_miss, g.l_min, g.l_max = self.l_hit, self.l_miss, self.l_min, self.l_max
        g.res, g.ox, g.oy = self.res, self.ox, self.oy
        h, w = self.logodds.shape
        g._alloc(w, h)
        g._scan_id = 0
        return g

    def ensure(self, xmin: float, ymin: float, xmax: float, ymax: float) -> bool:
        """Grow (unless fixed) so that the box plus a small border fits; returns whether it re-allocated."""
        if self.fixed:
            return False
        h, w = self.logodds.shape
        border = 0.25 * self.margin_m
        x1, y1 = self.ox + w * self.res, self.oy + h * self.res
        if xmin - border >= self.ox and ymin - border >= self.oy and xmax + border <= x1 and ymax + border <= y1:
            return False
        grow = lambda d: int(math.ceil(d / self.res))  # noqa: E731
        left = grow(self.ox - (xmin - self.margin_m)) if xmin - border < self.ox else 0
        bottom = grow(self.oy - (ymin - self.margin_m)) if ymin - border < self.oy else 0
        right = grow((xmax + self.margin_m) - x1) if xmax + border > x1 else 0
        top = grow((ymax + self.margin_m) - y1) if ymax + border > y1 else 0
        old_l, old_k = self.logodds, self.known
        self._alloc(w + left + right, h + bottom + top)
        self.logodds[bottom : bottom + h, left : left + w] = old_l
        self.known[bottom : bottom + h, left : left + w] = old_k
        self.ox -= left * self.res
        self.oy -= bottom * self.res
        return True

    def integrate(self, pose: tuple[float, float, float], hits: np.ndarray, frees: np.ndarray) -> None:
        """Add one scan (sensor-frame hit and free end points) taken at ``pose``."""
        hits = np.ascontiguousarray(hits, dtype=np.float64).reshape(-1, 2)
        frees = np.ascontiguousarray(frees, dtype=np.float64).reshape(-1, 2)
        if not self.fixed:
            ends = np.vstack((hits, frees))
            if ends.shape[0]:
                r = float(np.sqrt((ends**2).sum(axis=1)).max())
                self.ensure(pose[0] - r, pose[1] - r, pose[0] + r, pose[1] + r)
            else:
                self.ensure(pose[0], pose[1], pose[0], pose[1])
        self._scan_id += 1
        if self._scan_id >= 2**31 - 2:
            self.stamp[:] = 0
            self._scan_id = 1
        _integrate(
            self.logodds, self.known, self.stamp, self._scan_id, self.ox, self.oy, self.res,
            float(pose[0]), float(pose[1]), float(pose[2]), hits, frees,
            self.l_hit, self.l_miss, self.l_min, self.l_max,
        )  # fmt: skip

    def cells(self) -> np.ndarray:
        """int8 occupancy in percent, -1 unknown (row 0 = bottom row)."""
        p = 1.0 / (1.0 + np.exp(-self.logodds.astype(np.float64)))
        out = np.rint(100.0 * p).astype(np.int8)
        out[~self.known] = -1
        return out
