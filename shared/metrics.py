"""Metrics shared by the SLAM, training, evaluation and tests.

* uncertainty of a pose covariance: :func:`d_optimality`, :func:`pose_entropy`;
* map completeness: :class:`CompletenessMeter` (against the observable cells, tolerant of the wall face by one
  cell), :func:`completeness` (cell by cell), :func:`completeness_literal` (all cells);
* trajectory accuracy: :func:`relation_errors` (Kümmerle et al. 2009) and :func:`ate` (absolute trajectory error).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


# --- uncertainty ---------------------------------------------------------------------------------------------
def _log_det_pd(cov: np.ndarray) -> float | None:
    """``log det`` of the symmetric part of ``cov``, or None unless it is (finite and) positive definite.

    A pose covariance is 3x3: there the pivots of a closed-form LDL^T factorisation give both the test and the
    determinant, much faster than ``eigvalsh`` (the SLAM computes both metrics every frame); other sizes use the
    eigenvalues."""
    m = np.asarray(cov, dtype=np.float64)
    if m.shape == (3, 3):
        (a, b, c), (d, e, f), (g, h, i) = m.tolist()
        xy, xt, yt = 0.5 * (b + d), 0.5 * (c + g), 0.5 * (f + h)
        # the pivots of an LDL^T (Cholesky) factorisation: all positive iff positive definite, and their product
        # is the determinant (backward stable, unlike the cofactor expansion at condition numbers ~1e9)
        p0 = a
        if not p0 > 0.0:
            return None
        p1 = e - xy * xy / p0
        if not p1 > 0.0:
            return None
        l21 = (yt - xt * xy / p0) / p1
        p2 = i - xt * xt / p0 - l21 * l21 * p1
        if not (p2 > 0.0 and math.isfinite(p0 * p1 * p2)):
            return None
        return math.log(p0) + math.log(p1) + math.log(p2)
    ev = np.linalg.eigvalsh(0.5 * (m + m.T))
    if not np.all(np.isfinite(ev)) or np.any(ev <= 0.0):
        return None
    return float(np.sum(np.log(ev)))


def d_optimality(cov: np.ndarray) -> float:
    """D-optimality ``exp(mean(log(eig(cov))))`` (geometric mean of the eigenvalues, ``det^(1/n)``); ``inf`` if not
    positive definite."""
    log_det = _log_det_pd(cov)
    return math.inf if log_det is None else math.exp(log_det / np.shape(cov)[0])


def pose_entropy(cov: np.ndarray) -> float:
    """Differential entropy of a Gaussian, ``0.5 * log((2 pi e)^n det(cov))`` in nats (n = 3 for a 2D pose); ``inf``
    if not positive definite."""
    log_det = _log_det_pd(cov)
    if log_det is None:
        return math.inf
    return 0.5 * (np.shape(cov)[0] * math.log(2.0 * math.pi * math.e) + log_det)


# --- maps ----------------------------------------------------------------------------------------------------
def known_mask(cells: np.ndarray) -> np.ndarray:
    """Known cells of an occupancy grid in the ROS convention (-1 unknown, 0..100 known)."""
    return np.asarray(cells) >= 0


def completeness(known: np.ndarray, observable: np.ndarray) -> float:
    """Share of the observable cells that are known (0 when nothing is observable), cell by cell."""
    known = np.asarray(known, dtype=bool)
    observable = np.asarray(observable, dtype=bool)
    if known.shape != observable.shape:
        raise ValueError(f"known mask {known.shape} and observable mask {observable.shape} differ in shape")
    n = int(observable.sum())
    return float((known & observable).sum()) / n if n else 0.0


class CompletenessMeter:
    """Completeness against an observable mask, tolerant of the wall face by one cell.

    A LiDAR sees a wall's *face*, the edge between the last free cell and the wall cell. A beam end point that lands,
    by 1 cm of range noise or a few cm of pose drift, on the free side of that edge leaves the wall cell untouched,
    however long the robot looks: measured on env1, cell-by-cell completeness stalls at 96-97% after 1500 s of
    exploration for that reason alone. So a *surface* cell (an observable cell with an unobservable 8-neighbour or
    the grid edge beside it: the wall faces) also counts as mapped when any cell of its 3x3 neighbourhood is known.
    Every other observable cell must itself be known. Precomputes the neighbour indices once per mask, so a call
    costs a gather over the surface cells only.
    """

    def __init__(self, observable: np.ndarray):
        self.observable = np.asarray(observable, dtype=bool)
        h, w = self.observable.shape
        padded = np.pad(self.observable, 1, constant_values=False)
        unobservable_near = np.zeros_like(self.observable)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                unobservable_near |= ~padded[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
        self.surface = self.observable & unobservable_near
        rows, cols = np.nonzero(self.surface)
        offsets = np.array([(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)])
        nr = np.clip(rows[:, None] + offsets[None, :, 0], 0, h - 1)
        nc = np.clip(cols[:, None] + offsets[None, :, 1], 0, w - 1)
        self._surface_flat = rows * w + cols
        self._neighbours_flat = nr * w + nc
        self._interior = self.observable & ~self.surface
        self._n = int(self.observable.sum())

    def __call__(self, known: np.ndarray) -> float:
        known = np.asarray(known, dtype=bool)
        if known.shape != self.observable.shape:
            raise ValueError(f"known mask {known.shape} and observable mask {self.observable.shape} differ in shape")
        if not self._n:
            return 0.0
        flat = known.ravel()
        mapped = int((known & self._interior).sum()) + int(flat[self._neighbours_flat].any(axis=1).sum())
        return mapped / self._n


def completeness_literal(known: np.ndarray) -> float:
    """The paper's literal variant: known cells / all cells of the grid."""
    known = np.asarray(known, dtype=bool)
    return float(known.sum()) / known.size if known.size else 0.0


# --- trajectories --------------------------------------------------------------------------------------------
def _wrap(a):
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def load_relations(path: str | Path) -> np.ndarray:
    """Relations file of Kümmerle et al. (``t1 t2 x y z roll pitch yaw`` per line) as an ``(N, 5)`` array of
    ``t1, t2, x, y, yaw``."""
    rows = []
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) < 8 or line.lstrip().startswith("#"):
            continue
        t1, t2, x, y, _z, _roll, _pitch, yaw = map(float, parts[:8])
        rows.append((t1, t2, x, y, yaw))
    return np.array(rows, dtype=np.float64).reshape(-1, 5)


@dataclass
class RelationErrors:
    """Per-relation errors (metres, radians) of the relations whose both stamps had a pose."""

    trans_m: np.ndarray
    rot_rad: np.ndarray
    used: int
    missing: int
    missing_stamps: list[float] = field(default_factory=list)

    def summary(self) -> dict:
        t, r = self.trans_m, np.degrees(self.rot_rad)
        ok = t.size > 0
        return {
            "trans_err_mean_m": float(t.mean()) if ok else math.nan,
            "trans_err_std_m": float(t.std()) if ok else math.nan,
            "trans_err_max_m": float(t.max()) if ok else math.nan,
            "rot_err_mean_deg": float(r.mean()) if ok else math.nan,
            "rot_err_std_deg": float(r.std()) if ok else math.nan,
            "rot_err_max_deg": float(r.max()) if ok else math.nan,
            "relations": int(self.used),
            "relations_missing": int(self.missing),
        }


def relation_errors(
    est_poses_by_stamp: dict[float, tuple[float, float, float]] | tuple[np.ndarray, np.ndarray],
    relations: np.ndarray,
    tol_s: float = 1e-3,
) -> RelationErrors:
    """Relation metric of Kümmerle et al. 2009.

    ``est_poses_by_stamp`` maps a scan stamp (s) to the estimated pose (x, y, theta), or is a pair
    ``(stamps (N,), poses (N, 3))``. ``relations`` is ``(M, 5)``: ``t1, t2, x, y, yaw`` = true motion from the pose at
    ``t1`` to the pose at ``t2`` in the frame of ``t1``. For each relation the error is ``inv(ref) * est`` with
    ``est = inv(P(t1)) * P(t2)``; we report its translation norm and absolute angle. A relation whose stamp has no
    pose within ``tol_s`` counts as missing (never dropped silently).
    """
    if isinstance(est_poses_by_stamp, dict):
        stamps = np.array(sorted(est_poses_by_stamp), dtype=np.float64)
        poses = np.array([est_poses_by_stamp[s] for s in stamps], dtype=np.float64).reshape(-1, 3)
    else:
        stamps = np.asarray(est_poses_by_stamp[0], dtype=np.float64)
        poses = np.asarray(est_poses_by_stamp[1], dtype=np.float64).reshape(-1, 3)
        order = np.argsort(stamps, kind="stable")
        stamps, poses = stamps[order], poses[order]
    rel = np.asarray(relations, dtype=np.float64).reshape(-1, 5)

    def lookup(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if stamps.size == 0:
            return np.zeros(t.shape, dtype=np.int64), np.zeros(t.shape, dtype=bool)
        i = np.clip(np.searchsorted(stamps, t), 1, max(stamps.size - 1, 1))
        i0 = np.clip(i - 1, 0, stamps.size - 1)
        i1 = np.clip(i, 0, stamps.size - 1)
        pick = np.where(np.abs(stamps[i0] - t) <= np.abs(stamps[i1] - t), i0, i1)
        return pick, np.abs(stamps[pick] - t) <= tol_s

    i1, ok1 = lookup(rel[:, 0])
    i2, ok2 = lookup(rel[:, 1])
    ok = ok1 & ok2
    missing_stamps = sorted(set(rel[~ok1, 0].tolist()) | set(rel[~ok2, 1].tolist()))
    r = rel[ok]
    p1, p2 = poses[i1[ok]], poses[i2[ok]]
    # est = inv(p1) * p2
    c, s = np.cos(p1[:, 2]), np.sin(p1[:, 2])
    dx, dy = p2[:, 0] - p1[:, 0], p2[:, 1] - p1[:, 1]
    ex, ey, et = c * dx + s * dy, -s * dx + c * dy, _wrap(p2[:, 2] - p1[:, 2])
    # err = inv(ref) * est
    cr, sr = np.cos(r[:, 4]), np.sin(r[:, 4])
    ddx, ddy = ex - r[:, 2], ey - r[:, 3]
    errx, erry = cr * ddx + sr * ddy, -sr * ddx + cr * ddy
    errt = _wrap(et - r[:, 4])
    return RelationErrors(
        trans_m=np.hypot(errx, erry),
        rot_rad=np.abs(errt),
        used=int(ok.sum()),
        missing=int((~ok).sum()),
        missing_stamps=missing_stamps,
    )


def align_se2(est_xy: np.ndarray, truth_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid 2D alignment (Umeyama without scale): returns ``(R (2,2), t (2,))`` with
    ``truth ~ R @ est + t``."""
    a = np.asarray(est_xy, dtype=np.float64)
    b = np.asarray(truth_xy, dtype=np.float64)
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    h = (a - ma).T @ (b - mb)
    u, _s, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    return rot, mb - rot @ ma


def ate(est_xy: np.ndarray, truth_xy: np.ndarray, align: bool = False) -> float:
    """Absolute trajectory error: RMSE of the positions (m). Frames are taken to coincide unless ``align``, which
    first fits the best rigid SE(2) transform of the estimate onto the truth."""
    a = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(truth_xy, dtype=np.float64).reshape(-1, 2)
    if a.shape != b.shape:
        raise ValueError(f"estimate {a.shape} and truth {b.shape} differ in shape")
    if a.shape[0] == 0:
        return math.nan
    if align and a.shape[0] >= 2:
        rot, t = align_se2(a, b)
        a = a @ rot.T + t
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def nees(err: np.ndarray, cov: np.ndarray) -> float:
    """Normalised estimation error squared ``e^T cov^-1 e`` (the heading component of ``err`` is wrapped)."""
    e = np.asarray(err, dtype=np.float64).copy()
    if e.size == 3:
        e[2] = float(_wrap(e[2]))
    return float(e @ np.linalg.solve(np.asarray(cov, dtype=np.float64), e))
