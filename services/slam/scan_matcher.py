"""2D scan matching against a likelihood field (numba, ``cache=True``).

A *likelihood field* is a grid whose cell holds ``exp(-d^2 / (2 sigma^2))``, ``d`` the distance from the cell centre
to the nearest map point (the max over points of a Gaussian splat, so point density does not bias it). A scan is
matched to it in two steps:

1. **correlative search** over a discrete window (cells x cells x angle steps), exact by multi-level branch and
   bound (Olson 2009, Hess et al. 2016): a block of ``2^l x 2^l`` cell offsets is bounded by a max-pooled pyramid
   level, blocks are expanded depth first, best child first, and pruned when their bound cannot beat the best
   full-resolution score (or the caller's minimum score);
2. **Gauss-Newton** refinement of ``sum_i (1 - M(T p_i))^2`` with bilinear interpolation of the field ``M``; the
   Gauss-Newton Hessian gives the covariance of the match (scaled by the residual variance, with a floor).

Scores are the mean field value over the scan's points (0..1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from daslam.slam import se2


# --- numba kernels -------------------------------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def _splat(field, ox, oy, res, pts, sigma):
    """Max-splat ``exp(-d^2 / 2 sigma^2)`` of every point into ``field``. The Gaussian is separable, so each point
    costs 2 (2 rad + 1) exponentials instead of (2 rad + 1)^2."""
    h, w = field.shape
    rad = int(math.ceil(3.0 * sigma / res))
    inv2s2 = 1.0 / (2.0 * sigma * sigma)
    ex = np.empty(2 * rad + 1)
    ey = np.empty(2 * rad + 1)
    for n in range(pts.shape[0]):
        px = pts[n, 0]
        py = pts[n, 1]
        cu = int(math.floor((px - ox) / res))
        cv = int(math.floor((py - oy) / res))
        if cu < -rad or cv < -rad or cu >= w + rad or cv >= h + rad:
            continue
        r0 = max(cv - rad, 0)
        r1 = min(cv + rad + 1, h)
        c0 = max(cu - rad, 0)
        c1 = min(cu + rad + 1, w)
        for r in range(r0, r1):
            dy = oy + (r + 0.5) * res - py
            ey[r - r0] = math.exp(-dy * dy * inv2s2)
        for c in range(c0, c1):
            dx = ox + (c + 0.5) * res - px
            ex[c - c0] = math.exp(-dx * dx * inv2s2)
        for r in range(r0, r1):
            vy = ey[r - r0]
            for c in range(c0, c1):
                val = vy * ex[c - c0]
                if val > field[r, c]:
                    field[r, c] = val


@numba.njit(cache=True, nogil=True)
def _pool_levels(field, levels):
    """P[l][r, c] = max(field[r:r+2^l, c:c+2^l]) (clipped at the border), l = 0..levels."""
    h, w = field.shape
    P = np.empty((levels + 1, h, w), dtype=np.float32)
    P[0] = field
    for lv in range(1, levels + 1):
        s = 1 << (lv - 1)
        for r in range(h):
            for c in range(w):
                _pool_cell(P, lv, r, c, s, h, w)
    return P


@numba.njit(cache=True, nogil=True, inline="always")
def _pool_cell(P, lv, r, c, s, h, w):
    """P[lv][r, c] = the max of the four level lv-1 cells (r|r+s, c|c+s) that exist."""
    m = P[lv - 1, r, c]
    if c + s < w and P[lv - 1, r, c + s] > m:
        m = P[lv - 1, r, c + s]
    if r + s < h:
        if P[lv - 1, r + s, c] > m:
            m = P[lv - 1, r + s, c]
        if c + s < w and P[lv - 1, r + s, c + s] > m:
            m = P[lv - 1, r + s, c + s]
    P[lv, r, c] = m


@numba.njit(cache=True, nogil=True)
def _pool_points(P, levels, data, ox, oy, res, pts, rad):
    """Update the pyramid ``P`` (see :func:`_pool_levels`) after ``pts`` were splatted into ``data`` with reach
    ``rad`` cells: level 0 changed within ``rad`` cells of each point; level l cell (r, c) covers rows and columns
    r..r+2^l-1, so its dirty patch reaches 2^l - 1 cells further down and left. Work is per point, not per box."""
    h = P.shape[1]
    w = P.shape[2]
    for n in range(pts.shape[0]):
        cu = int(math.floor((pts[n, 0] - ox) / res))
        cv = int(math.floor((pts[n, 1] - oy) / res))
        for r in range(max(cv - rad, 0), min(cv + rad + 1, h)):
            for c in range(max(cu - rad, 0), min(cu + rad + 1, w)):
                P[0, r, c] = data[r, c]
    for lv in range(1, levels + 1):
        s = 1 << (lv - 1)
        ext = (1 << lv) - 1
        for n in range(pts.shape[0]):
            cu = int(math.floor((pts[n, 0] - ox) / res))
            cv = int(math.floor((pts[n, 1] - oy) / res))
            for r in range(max(cv - rad - ext, 0), min(cv + rad + 1, h)):
                for c in range(max(cu - rad - ext, 0), min(cu + rad + 1, w)):
                    _pool_cell(P, lv, r, c, s, h, w)


@numba.njit(cache=True, nogil=True)
def _block_score(P, lv, ui, vi, a, ddx, ddy):
    h = P.shape[1]
    w = P.shape[2]
    sc = 0.0
    for i in range(ui.shape[1]):
        cc = ui[a, i] + ddx
        rr = vi[a, i] + ddy
        if cc >= 0 and rr >= 0 and cc < w and rr < h:
            sc += P[lv, rr, cc]
    return sc


@numba.njit(cache=True, nogil=True)
def _bnb_search(P, levels, ox, oy, res, pts, x0, y0, th0, w, n_ang, d_ang, min_score):
    """Exact branch and bound over the discrete poses (x0 + dx res, y0 + dy res, th0 + da d_ang), |dx|, |dy| <= w
    cells, |da| <= n_ang (Olson 2009 / Hess et al. 2016): a block of 2^l x 2^l offsets is bounded by the max-pooled
    field of level l; depth first, best child first, pruned by the best full-resolution score.

    Returns (dx, dy, da, mean score); mean score -1 when no pose reaches ``min_score``."""
    n = pts.shape[0]
    na = 2 * n_ang + 1
    ui = np.empty((na, n), dtype=np.int64)
    vi = np.empty((na, n), dtype=np.int64)
    for a in range(na):
        th = th0 + (a - n_ang) * d_ang
        c = math.cos(th)
        s = math.sin(th)
        for i in range(n):
            qx = x0 + c * pts[i, 0] - s * pts[i, 1]
            qy = y0 + s * pts[i, 0] + c * pts[i, 1]
            ui[a, i] = int(math.floor((qx - ox) / res))
            vi[a, i] = int(math.floor((qy - oy) / res))
    size = 1 << levels
    nb = (2 * w) // size + 1
    ntop = na * nb * nb
    cap = ntop + 8 * (levels + 2)
    st_a = np.empty(cap, dtype=np.int64)
    st_x = np.empty(cap, dtype=np.int64)
    st_y = np.empty(cap, dtype=np.int64)
    st_l = np.empty(cap, dtype=np.int64)
    st_s = np.empty(cap, dtype=np.float64)
    top = np.empty(ntop, dtype=np.float64)
    for a in range(na):
        for bx in range(nb):
            for by in range(nb):
                top[(a * nb + bx) * nb + by] = _block_score(P, levels, ui, vi, a, -w + size * bx, -w + size * by)
    order = np.argsort(top)  # ascending: the best ends on top of the stack
    sp = 0
    for oi in range(ntop):
        idx = order[oi]
        a = idx // (nb * nb)
        rem = idx - a * nb * nb
        bx = rem // nb
        by = rem - bx * nb
        st_a[sp] = a
        st_x[sp] = -w + size * bx
        st_y[sp] = -w + size * by
        st_l[sp] = levels
        st_s[sp] = top[idx]
        sp += 1
    best = min_score * n
    found = False
    bdx = 0
    bdy = 0
    bda = 0
    ch_x = np.empty(4, dtype=np.int64)
    ch_y = np.empty(4, dtype=np.int64)
    ch_s = np.empty(4, dtype=np.float64)
    while sp > 0:
        sp -= 1
        a = st_a[sp]
        dx = st_x[sp]
        dy = st_y[sp]
        lv = st_l[sp]
        sc = st_s[sp]
        if sc <= best:
            continue
        if lv == 0:
            best = sc
            found = True
            bdx = dx
            bdy = dy
            bda = a - n_ang
            continue
        half = 1 << (lv - 1)
        m = 0
        for q in range(4):
            cx = dx + (half if (q & 1) else 0)
            cy = dy + (half if (q & 2) else 0)
            if cx > w or cy > w:
                continue
            cs = _block_score(P, lv - 1, ui, vi, a, cx, cy)
            if cs > best:
                ch_x[m] = cx
                ch_y[m] = cy
                ch_s[m] = cs
                m += 1
        # push ascending so that the best child is popped first
        for _ in range(m):
            lo = 0
            for q in range(1, m):
                if ch_s[q] < ch_s[lo]:
                    lo = q
            st_a[sp] = a
            st_x[sp] = ch_x[lo]
            st_y[sp] = ch_y[lo]
            st_l[sp] = lv - 1
            st_s[sp] = ch_s[lo]
            sp += 1
            ch_s[lo] = np.inf
    if not found:
        return 0, 0, 0, -1.0
    return bdx, bdy, bda, best / max(n, 1)


@numba.njit(cache=True, nogil=True)
def _eval_gn(field, ox, oy, res, pts, x, y, th, H, g):
    """Mean field value, sum of squared residuals and the Gauss-Newton system at pose (x, y, th)."""
    h, w = field.shape
    c = math.cos(th)
    s = math.sin(th)
    for a in range(3):
        g[a] = 0.0
        for b in range(3):
            H[a, b] = 0.0
    tot = 0.0
    sse = 0.0
    n = pts.shape[0]
    for i in range(n):
        px = pts[i, 0]
        py = pts[i, 1]
        qx = x + c * px - s * py
        qy = y + s * px + c * py
        u = (qx - ox) / res - 0.5
        v = (qy - oy) / res - 0.5
        i0 = int(math.floor(u))
        j0 = int(math.floor(v))
        if i0 < 0 or j0 < 0 or i0 + 1 >= w or j0 + 1 >= h:
            sse += 1.0
            continue
        fu = u - i0
        fv = v - j0
        m00 = field[j0, i0]
        m10 = field[j0, i0 + 1]
        m01 = field[j0 + 1, i0]
        m11 = field[j0 + 1, i0 + 1]
        m = (1 - fv) * ((1 - fu) * m00 + fu * m10) + fv * ((1 - fu) * m01 + fu * m11)
        dmu = ((1 - fv) * (m10 - m00) + fv * (m11 - m01)) / res
        dmv = ((1 - fu) * (m01 - m00) + fu * (m11 - m10)) / res
        r = 1.0 - m
        tot += m
        sse += r * r
        # d r / d (x, y, th)
        j_0 = -dmu
        j_1 = -dmv
        j_2 = -(dmu * (-s * px - c * py) + dmv * (c * px - s * py))
        J = (j_0, j_1, j_2)
        for a in range(3):
            g[a] += J[a] * r
            for b in range(3):
                H[a, b] += J[a] * J[b]
    return tot / max(n, 1), sse


@numba.njit(cache=True, nogil=True)
def _refine(field, ox, oy, res, pts, x, y, th, iters, max_step):
    H = np.zeros((3, 3))
    g = np.zeros(3)
    score, sse = _eval_gn(field, ox, oy, res, pts, x, y, th, H, g)
    lam = 1e-3
    for _ in range(iters):
        A = H.copy()
        for a in range(3):
            A[a, a] += lam * (H[a, a] + 1e-9)
        delta = -np.linalg.solve(A, g)
        if abs(delta[0]) > max_step or abs(delta[1]) > max_step:
            sc = max_step / max(abs(delta[0]), abs(delta[1]))
            delta *= sc
        H2 = np.zeros((3, 3))
        g2 = np.zeros(3)
        s2, sse2 = _eval_gn(field, ox, oy, res, pts, x + delta[0], y + delta[1], th + delta[2], H2, g2)
        if sse2 < sse:
            x += delta[0]
            y += delta[1]
            th += delta[2]
            H = H2
            g = g2
            score = s2
            conv = abs(sse - sse2) < 1e-7 * (1.0 + sse)
            sse = sse2
            lam = max(lam * 0.3, 1e-6)
            if conv or (abs(delta[0]) < 1e-5 and abs(delta[1]) < 1e-5 and abs(delta[2]) < 1e-6):
                break
        else:
            lam *= 10.0
            if lam > 1e4:
                break
    return x, y, th, score, sse, H


# --- Python API ----------------------------------------------------------------------------------------------
@dataclass
class LikelihoodField:
    """A likelihood field in world coordinates; cell (row 0, col 0) has its corner at (origin_x, origin_y)."""

    data: np.ndarray  # float32 (H, W)
    origin_x: float
    origin_y: float
    resolution: float
    _pooled: dict | None = None

    @classmethod
    def from_points(
        cls,
        points: np.ndarray,
        box: tuple[float, float, float, float],
        resolution_m: float,
        sigma_m: float,
        pad_m: float = 0.0,
    ) -> "LikelihoodField":
        """Field from world points ``(N, 2)`` over ``box = (xmin, ymin, xmax, ymax)`` shrunk to the points' extent
        (plus ``pad_m`` and the splat's reach)."""
        xmin, ymin, xmax, ymax = box
        if points.shape[0]:
            reach = pad_m + 3.0 * sigma_m + resolution_m
            xmin = max(xmin, float(points[:, 0].min()) - reach)
            ymin = max(ymin, float(points[:, 1].min()) - reach)
            xmax = min(xmax, float(points[:, 0].max()) + reach)
            ymax = min(ymax, float(points[:, 1].max()) + reach)
        if xmax <= xmin or ymax <= ymin:
            xmax, ymax = xmin + resolution_m, ymin + resolution_m
        ox = math.floor(xmin / resolution_m) * resolution_m
        oy = math.floor(ymin / resolution_m) * resolution_m
        w = max(int(math.ceil((xmax - ox) / resolution_m)), 2)
        h = max(int(math.ceil((ymax - oy) / resolution_m)), 2)
        data = np.zeros((h, w), dtype=np.float32)
        if points.shape[0]:
            _splat(data, ox, oy, resolution_m, np.ascontiguousarray(points, dtype=np.float64), sigma_m)
        return cls(data, ox, oy, resolution_m, {})

    @classmethod
    def empty(cls, box: tuple[float, float, float, float], resolution_m: float) -> "LikelihoodField":
        """An all-zero field covering ``box`` (cell-aligned), to be filled by :meth:`add_points`."""
        xmin, ymin, xmax, ymax = box
        ox = math.floor(xmin / resolution_m) * resolution_m
        oy = math.floor(ymin / resolution_m) * resolution_m
        w = max(int(math.ceil((xmax - ox) / resolution_m)), 2)
        h = max(int(math.ceil((ymax - oy) / resolution_m)), 2)
        return cls(np.zeros((h, w), dtype=np.float32), ox, oy, resolution_m, {})

    def covers(self, box: tuple[float, float, float, float]) -> bool:
        h, w = self.data.shape
        return (box[0] >= self.origin_x and box[1] >= self.origin_y
                and box[2] <= self.origin_x + w * self.resolution and box[3] <= self.origin_y + h * self.resolution)  # fmt: skip

    def grown(self, box: tuple[float, float, float, float]) -> "LikelihoodField":
        """A copy covering this field and ``box`` (cells stay aligned; a cached pyramid is carried over)."""
        h, w = self.data.shape
        res = self.resolution
        x1, y1 = self.origin_x + w * res, self.origin_y + h * res
        out = LikelihoodField.empty((min(box[0], self.origin_x), min(box[1], self.origin_y),
                                     max(box[2], x1), max(box[3], y1)), res)  # fmt: skip
        c0 = int(round((self.origin_x - out.origin_x) / res))
        r0 = int(round((self.origin_y - out.origin_y) / res))
        out.data[r0 : r0 + h, c0 : c0 + w] = self.data
        for lv, arr in (self._pooled or {}).items():
            # exact when the old border holds zeros at least 2^lv cells deep (callers pad their points by more)
            big = np.zeros((lv + 1,) + out.data.shape, dtype=np.float32)
            big[:, r0 : r0 + h, c0 : c0 + w] = arr
            out._pooled = {lv: big}
        return out

    def add_points(self, points: np.ndarray, sigma_m: float) -> None:
        """Max-splat more points (which must lie inside the field, see :meth:`covers`) and update the cached
        pyramid over the touched cells only."""
        if points.shape[0] == 0:
            return
        res = self.resolution
        _splat(self.data, self.origin_x, self.origin_y, res, np.ascontiguousarray(points, dtype=np.float64), sigma_m)
        if self._pooled:
            rad = int(math.ceil(3.0 * sigma_m / res)) + 1
            p = np.ascontiguousarray(points, dtype=np.float64)
            for lv, arr in self._pooled.items():
                _pool_points(arr, lv, self.data, self.origin_x, self.origin_y, res, p, rad)

    def pooled(self, levels: int) -> np.ndarray:
        """Max-pooled pyramid ``(levels + 1, H, W)`` (cached; a deeper cached one serves too)."""
        if self._pooled is None:
            self._pooled = {}
        for lv, arr in self._pooled.items():
            if lv >= levels:
                return arr
        arr = _pool_levels(self.data, levels)
        self._pooled = {levels: arr}
        return arr

    def score(self, pose: se2.Pose, pts: np.ndarray) -> float:
        H = np.zeros((3, 3))
        g = np.zeros(3)
        s, _ = _eval_gn(self.data, self.origin_x, self.origin_y, self.resolution, _f64(pts), *pose, H, g)
        return float(s)


@dataclass
class MatchResult:
    pose: se2.Pose  # world pose of the scan
    score: float  # mean field value after refinement (0..1)
    search_score: float  # mean field value of the best discrete pose
    cov: np.ndarray  # 3x3 covariance (x, y, theta) in world axes
    hessian: np.ndarray  # Gauss-Newton Hessian (world axes)
    n_points: int
    refine_shift_m: float  # how far Gauss-Newton moved from the discrete optimum


def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def match(
    field: LikelihoodField,
    pts: np.ndarray,
    prior: se2.Pose,
    window_xy_m: float,
    window_theta_rad: float,
    step_theta_rad: float,
    max_levels: int = 1,
    min_score: float = 0.0,
    gn_iterations: int = 20,
    cov_scale: float = 1.0,
    sd_floor_xy_m: float = 0.005,
    sd_floor_theta_rad: float = 0.002,
    sd_max_xy_m: float = 1.0,
    sd_max_theta_rad: float = 0.5,
) -> MatchResult:
    """Match the scan points ``pts`` (sensor frame, ``(N, 2)``) to ``field`` around the world pose ``prior``."""
    p = _f64(pts)
    res = field.resolution
    w = max(int(round(window_xy_m / res)), 0)
    n_ang = max(int(round(window_theta_rad / step_theta_rad)), 0) if step_theta_rad > 0 else 0
    levels = 0
    while levels < max_levels and (1 << (levels + 1)) <= max(w, 1):
        levels += 1
    P = field.pooled(levels)
    dx, dy, da, sscore = _bnb_search(
        P, levels, field.origin_x, field.origin_y, res, p, prior[0], prior[1], prior[2], w, n_ang, step_theta_rad,
        min_score,
    )  # fmt: skip
    if sscore < 0:  # nothing reaches min_score: refine from the prior so the caller still sees a score
        dx = dy = da = 0
    x0, y0, t0 = prior[0] + dx * res, prior[1] + dy * res, prior[2] + da * step_theta_rad
    x, y, th, score, sse, H = _refine(
        field.data, field.origin_x, field.origin_y, res, p, x0, y0, t0, gn_iterations, res
    )
    n = p.shape[0]
    cov = covariance_from_hessian(
        H, sse, n, cov_scale, sd_floor_xy_m, sd_floor_theta_rad, sd_max_xy_m, sd_max_theta_rad
    )
    return MatchResult(
        pose=(float(x), float(y), float(se2.wrap(th))),
        score=float(score),
        search_score=float(sscore),
        cov=cov,
        hessian=H,
        n_points=n,
        refine_shift_m=float(math.hypot(x - x0, y - y0)),
    )


def covariance_from_hessian(
    H: np.ndarray,
    sse: float,
    n: int,
    scale: float,
    floor_xy: float,
    floor_theta: float,
    max_xy: float,
    max_theta: float,
) -> np.ndarray:
    """``scale * s^2 * H^-1`` with ``s^2 = sse / (n - 3)``; each eigen-direction clamped between the floors and caps
    (a degenerate direction, e.g. along a corridor, gets the cap instead of infinity)."""
    s2 = sse / max(n - 3, 1)
    # scale the parameters so translation and rotation are commensurate before the eigen-decomposition
    d = np.array([1.0 / floor_xy, 1.0 / floor_xy, 1.0 / floor_theta])
    Hs = (H / s2) / np.outer(d, d) / scale  # information of the scaled parameters
    Hs = 0.5 * (Hs + Hs.T)
    ev, V = np.linalg.eigh(Hs)
    # covariance of scaled params: V diag(1/ev) V^T, clamp 1/ev into [1, (max/floor)^2]
    cap = max((max_xy / floor_xy) ** 2, (max_theta / floor_theta) ** 2)
    var = np.clip(1.0 / np.maximum(ev, 1e-300), 1.0, cap)
    cov = (V * var) @ V.T
    cov = cov / np.outer(d, d)
    # per-axis caps
    sd = np.sqrt(np.diag(cov))
    lim = np.array([max_xy, max_xy, max_theta])
    f = np.minimum(1.0, lim / np.maximum(sd, 1e-300))
    cov = cov * np.outer(f, f)
    return 0.5 * (cov + cov.T)


def scan_to_points(
    ranges: np.ndarray, angles: np.ndarray, range_min: float, range_max: float, use_max: float
) -> tuple[np.ndarray, np.ndarray, int]:
    """Hits ``(N, 2)`` in the sensor frame, the angles of the no-return beams, and the number of invalid beams.

    A beam is a *hit* when ``range_min <= r < min(range_max, use_max)`` (strictly below ``range_max``: lasers report
    no return at or above it, e.g. Intel's 81.83 m over 80 or ACES's 50 m at 50). A beam at or over ``range_max``
    (or ``+inf``) is a *no return*. NaN, negative and below-minimum ranges are invalid and ignored.
    """
    r = np.asarray(ranges, dtype=np.float64)
    finite = np.isfinite(r)
    posinf = np.isposinf(r)
    invalid = (~finite & ~posinf) | (finite & (r < max(range_min, 0.0)))
    no_return = posinf | (finite & (r >= range_max * (1.0 - 1e-6)))
    hit = finite & ~invalid & ~no_return & (r < use_max)
    rh = r[hit]
    ah = angles[hit]
    pts = np.column_stack((rh * np.cos(ah), rh * np.sin(ah)))
    return pts, angles[no_return], int(invalid.sum())
