"""iSAM2 pose graph over Pose2 keyframes, hardened against GTSAM's pitfalls.

* only new factors and values go to each ``isam.update``;
* the first pose gets a prior (no "Indeterminate linear system");
* every factor's keys are validated before it reaches iSAM2 (a factor on a key with no value corrupts iSAM2 for
  good): a bad factor is refused and counted;
* every factor is stored, so if iSAM2 throws anyway it is rebuilt from them (from the last good estimate) and the
  caller is told so.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from daslam.slam import se2


def key(i: int) -> int:
    return gtsam.symbol("x", i)


@dataclass
class StoredFactor:
    kind: str  # "prior" | "odom" | "match" | "loop"
    i: int
    j: int  # == i for a prior
    z: se2.Pose
    cov: np.ndarray
    robust_k: float | None = None

    def build(self) -> gtsam.NonlinearFactor:
        noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(self.cov, dtype=np.float64))
        if self.robust_k is not None:
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(self.robust_k), noise)
        if self.kind == "prior":
            return gtsam.PriorFactorPose2(key(self.i), gtsam.Pose2(*self.z), noise)
        return gtsam.BetweenFactorPose2(key(self.i), key(self.j), gtsam.Pose2(*self.z), noise)


class PoseGraph:
    def __init__(self, relinearize_threshold: float = 0.01, relinearize_skip: int = 1):
        self._params = gtsam.ISAM2Params()
        self._params.setRelinearizeThreshold(relinearize_threshold)
        self._params.relinearizeSkip = relinearize_skip
        self.reset()

    def reset(self) -> None:
        self.isam = gtsam.ISAM2(self._params)
        self.factors: list[StoredFactor] = []
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._pending_keys: set[int] = set()
        self._keys: set[int] = set()  # in iSAM2
        self._last: dict[int, se2.Pose] = {}  # last known estimate (initial guess until updated)
        self._pending_factors: list[StoredFactor] = []
        self.refused = 0
        self.rebuilds = 0
        self._has_prior = False

    # --- building ------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._keys) + len(self._pending_keys)

    def has(self, i: int) -> bool:
        return i in self._keys or i in self._pending_keys

    def add_pose(self, i: int, guess: se2.Pose) -> bool:
        if self.has(i) or not all(np.isfinite(guess)):
            self.refused += 1
            return False
        self._new_values.insert(key(i), gtsam.Pose2(*guess))
        self._pending_keys.add(i)
        self._last[i] = tuple(map(float, guess))
        return True

    def add_prior(self, i: int, pose: se2.Pose, cov: np.ndarray) -> bool:
        return self._add(StoredFactor("prior", i, i, tuple(map(float, pose)), np.asarray(cov, dtype=np.float64)))

    def add_between(self, kind: str, i: int, j: int, z: se2.Pose, cov: np.ndarray, robust_k: float | None = None):
        return self._add(StoredFactor(kind, i, j, tuple(map(float, z)), np.asarray(cov, dtype=np.float64), robust_k))

    def _add(self, f: StoredFactor) -> bool:
        ok = (
            self.has(f.i)
            and self.has(f.j)
            and all(np.isfinite(f.z))
            and f.cov.shape == (3, 3)
            and np.all(np.isfinite(f.cov))
            and np.all(np.linalg.eigvalsh(0.5 * (f.cov + f.cov.T)) > 0)
            and (f.kind == "prior" or f.i != f.j)
        )
        if not ok:
            self.refused += 1
            return False
        self._new_graph.add(f.build())
        self._pending_factors.append(f)
        if f.kind == "prior":
            self._has_prior = True
        return True

    # --- solving -------------------------------------------------------------------------------------------
    def update(self, extra_iterations: int = 0) -> str:
        """Push the pending factors and values into iSAM2; returns "" or what was recovered from."""
        if not self._pending_keys and self._new_graph.size() == 0:
            return ""
        if not self._has_prior:
            # never hand iSAM2 an unanchored system: hold everything back until a prior exists
            return "no prior yet"
        status = ""
        try:
            self.isam.update(self._new_graph, self._new_values)
            for _ in range(extra_iterations):
                self.isam.update()
        except Exception as exc:  # noqa: BLE001 - GTSAM raises RuntimeError subclasses and others
            status = f"isam2 rebuilt after {type(exc).__name__}: {str(exc).splitlines()[0][:80] if str(exc) else ''}"
            self.factors.extend(self._pending_factors)
            self._keys |= self._pending_keys
            self._clear_pending()
            self._rebuild()
            return status
        self.factors.extend(self._pending_factors)
        self._keys |= self._pending_keys
        self._clear_pending()
        return status

    def _clear_pending(self) -> None:
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._pending_keys = set()
        self._pending_factors = []

    def _rebuild(self) -> None:
        self.rebuilds += 1
        self.isam = gtsam.ISAM2(self._params)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for i in sorted(self._keys):
            values.insert(key(i), gtsam.Pose2(*self._last[i]))
        for f in self.factors:
            graph.add(f.build())
        self.isam.update(graph, values)
        self.refresh_all()

    # --- reading -------------------------------------------------------------------------------------------
    def estimate(self, i: int) -> se2.Pose:
        if i in self._keys:
            p = self.isam.calculateEstimatePose2(key(i))
            self._last[i] = (p.x(), p.y(), p.theta())
        return self._last[i]

    def refresh_all(self) -> dict[int, se2.Pose]:
        """Full estimate (O(n)): after loop closures."""
        if not self._keys:
            return {}
        arr = gtsam.utilities.extractPose2(self.isam.calculateEstimate())
        for i, row in zip(sorted(self._keys), arr):
            self._last[i] = (float(row[0]), float(row[1]), float(row[2]))
        return self._last

    def marginal_cov(self, i: int) -> np.ndarray:
        """Marginal covariance of pose ``i`` in its body frame (GTSAM's Pose2 tangent: x, y, theta)."""
        return np.asarray(self.isam.marginalCovariance(key(i)), dtype=np.float64)

    def edges(self) -> list[tuple[int, int, bool]]:
        return [(f.i, f.j, f.kind == "loop") for f in self.factors if f.kind != "prior"]
