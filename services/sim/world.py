"""The simulated world: a pybullet DIRECT scene of the map's walls and a kinematic TurtleBot3-Burger-like robot.

Kinematic motion with pybullet collision queries (not wheel-driven dynamics): docs/sim.md has the measured step cost
and fidelity behind this choice. Each command is integrated exactly over sub-steps; at each sub-step pybullet's
closest-point query against the walls (one static mesh of merged boxes) gives the LiDAR's clearance; when it falls below the
collision distance the contact point is found by bisection, the robot stops there and the frame says ``collided``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet

from daslam.shared.config import SimConfig

from .kinematics import Odometry, integrate
from .lidar import Lidar

WALL_HEIGHT_M = 0.5
LIDAR_HEIGHT_M = 0.17
PROBE_RADIUS_M = 1e-3
# the 12 triangles of a box over its 4 bottom (0-3) and 4 top (4-7) corners
_BOX_TRIANGLES = ((0, 1, 2), (0, 2, 3), (4, 6, 5), (4, 7, 6), (0, 4, 5), (0, 5, 1),
                  (1, 5, 6), (1, 6, 2), (2, 6, 7), (2, 7, 3), (3, 7, 4), (3, 4, 0))


def merge_boxes(solid: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the ``solid`` cells exactly with few axis-aligned boxes ``(row0, col0, rows, cols)``: runs of cells
    along each row, merged with identical runs of the rows above."""
    boxes: list[list[int]] = []
    open_runs: dict[tuple[int, int], list[int]] = {}
    for r in range(solid.shape[0]):
        row = solid[r]
        edges = np.flatnonzero(np.diff(np.concatenate(([0], row.view(np.int8), [0]))))
        runs = set(zip(edges[::2].tolist(), edges[1::2].tolist()))
        next_open = {}
        for c0, c1 in runs:
            box = open_runs.get((c0, c1))
            if box is not None:
                box[2] += 1
            else:
                box = [r, c0, 1, c1 - c0]
                boxes.append(box)
            next_open[(c0, c1)] = box
        open_runs = next_open
    return [tuple(b) for b in boxes]


@dataclass
class StepResult:
    collided: bool
    clearance_m: float


class World:
    """One map in one pybullet client. ``solid`` is (height, width), row 0 = bottom, origin = bottom-left corner."""

    def __init__(self, cfg: SimConfig):
        self.cfg = cfg
        self.client = pybullet.connect(pybullet.DIRECT)
        self.lidar = Lidar(cfg.lidar.beams, cfg.lidar.range_min_m, cfg.lidar.range_max_m, cfg.lidar.range_noise_sd_m)
        o = cfg.odom
        self.odometry = Odometry(o.trans_sd_m_per_sqrt_m, o.heading_sd_rad_per_sqrt_m, o.heading_sd_rad_per_sqrt_rad)
        self.walls: int | None = None
        self.solid = np.zeros((1, 1), dtype=bool)
        self.res = 1.0
        self.origin = (0.0, 0.0)
        self.pose = (0.0, 0.0, 0.0)
        self.time_s = 0.0
        self.boxes = 0
        probe = pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=PROBE_RADIUS_M, physicsClientId=self.client)
        self.probe = pybullet.createMultiBody(0.0, probe, basePosition=[0, 0, LIDAR_HEIGHT_M],
                                              physicsClientId=self.client)

    # --- scene -----------------------------------------------------------------------------------------------
    def load(self, solid: np.ndarray, resolution_m: float, origin_xy: tuple[float, float]) -> None:
        """Replace the walls by the boxes covering ``solid`` (one compound collision body)."""
        if self.walls is not None:
            pybullet.removeBody(self.walls, physicsClientId=self.client)
            self.walls = None
        self.solid = np.ascontiguousarray(solid, dtype=np.bool_)
        self.res, self.origin = float(resolution_m), (float(origin_xy[0]), float(origin_xy[1]))
        boxes = merge_boxes(self.solid)
        self.boxes = len(boxes)
        if not boxes:
            return
        # One static triangle mesh of all boxes: pybullet's compound shapes hold at most 16 children, and a mesh
        # keeps closest-point queries at one BVH lookup (about 7 us) however many boxes the map needs.
        corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
        vertices, indices = [], []
        for r0, c0, nr, nc in boxes:
            base = len(vertices)
            xy = self.origin + (np.array([c0, r0]) + corners * [nc, nr]) * self.res
            vertices += [[x, y, 0.0] for x, y in xy] + [[x, y, WALL_HEIGHT_M] for x, y in xy]
            indices += [base + i for tri in _BOX_TRIANGLES for i in tri]
        shape = pybullet.createCollisionShape(pybullet.GEOM_MESH, vertices=vertices, indices=indices,
                                              physicsClientId=self.client)
        self.walls = pybullet.createMultiBody(0.0, shape, physicsClientId=self.client)

    def close(self) -> None:
        if self.client is not None and pybullet.isConnected(self.client):
            pybullet.disconnect(self.client)
        self.client = None

    # --- queries ---------------------------------------------------------------------------------------------
    def clearance(self, pose) -> float:
        """Distance from the LiDAR at the robot's centre to the nearest wall, capped at the query horizon."""
        horizon = 2.0 * self.cfg.collision_distance_m
        if self.walls is None:
            return horizon
        pybullet.resetBasePositionAndOrientation(self.probe, [pose[0], pose[1], LIDAR_HEIGHT_M], [0, 0, 0, 1],
                                                 physicsClientId=self.client)
        pts = pybullet.getClosestPoints(self.probe, self.walls, horizon, physicsClientId=self.client)
        if not pts:
            return horizon
        return max(0.0, min(p[8] for p in pts) + PROBE_RADIUS_M)

    def inside_solid(self, pose) -> bool:
        col = int(math.floor((pose[0] - self.origin[0]) / self.res))
        row = int(math.floor((pose[1] - self.origin[1]) / self.res))
        h, w = self.solid.shape
        return not (0 <= row < h and 0 <= col < w) or bool(self.solid[row, col])

    def ray_test(self, pose, angles: np.ndarray, max_range: float) -> np.ndarray:
        """pybullet's own rays (for checking the fast caster): distance to the first wall, inf for no hit."""
        start = np.array([pose[0], pose[1], LIDAR_HEIGHT_M])
        a = pose[2] + angles
        ends = np.stack([start[0] + max_range * np.cos(a), start[1] + max_range * np.sin(a),
                         np.full_like(a, LIDAR_HEIGHT_M)], axis=1)
        hits = pybullet.rayTestBatch([start.tolist()] * len(a), ends.tolist(), physicsClientId=self.client)
        return np.array([h[2] * max_range if h[0] >= 0 else np.inf for h in hits])

    # --- motion ----------------------------------------------------------------------------------------------
    def reset(self, pose, rng: np.random.Generator) -> None:
        self.pose = (float(pose[0]), float(pose[1]), float(pose[2]))
        self.odometry.reset(self.pose)
        self.time_s = 0.0

    def step(self, v: float, w: float, rng: np.random.Generator) -> StepResult:
        """Hold (v, w) for one control period; stop at the contact point if the clearance limit is reached."""
        period, limit = self.cfg.control_period_s, self.cfg.collision_distance_m
        n = max(1, math.ceil(period / self.cfg.substep_s - 1e-9))
        dt = period / n
        start = self.pose
        collided = False
        clearance = self.clearance(self.pose)
        for _ in range(n):
            nxt = integrate(self.pose, v, w, dt)
            c = self.clearance(nxt)
            if c < limit or self.inside_solid(nxt):
                collided = True
                self.pose, clearance = self._contact(self.pose, v, w, dt, limit)
                break
            self.pose, clearance = nxt, c
        self.time_s += period
        self.odometry.update(start, self.pose, rng)
        return StepResult(collided=collided, clearance_m=clearance)

    def _contact(self, pose, v, w, dt, limit, iters: int = 12):
        """Bisect the sub-step for the last pose whose clearance is still at least ``limit``."""
        lo, hi = 0.0, dt
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            p = integrate(pose, v, w, mid)
            if self.clearance(p) >= limit and not self.inside_solid(p):
                lo = mid
            else:
                hi = mid
        p = integrate(pose, v, w, lo)
        return p, self.clearance(p)

    def scan(self, rng: np.random.Generator) -> np.ndarray:
        return self.lidar.scan(self.solid, self.res, self.origin, self.pose, rng)
