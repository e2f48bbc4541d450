"""SLAM quality in simulation (issue 3): trajectory error, loop closure, map accuracy and an honest covariance.

Sim and SLAM service logic run in one process (daslam.inprocess), the same code the processes run, for speed.
The robot follows two laps of a loop around Env-1's central block with a waypoint follower that reads the ground
truth (a test harness, not an agent).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from daslam.inprocess import InProcessWorld
from daslam.maps import load_map
from daslam.shared import config as config_mod

LOOP = [(3.5, 1.9), (3.5, 3.7), (1.5, 3.7), (1.5, 1.9)]  # counter-clockwise around env1's central block
START = (1.5, 1.9, 0.0)


def follow(world: InProcessWorld, waypoints, laps: int, max_steps: int = 4000):
    """Drive ``laps`` laps through ``waypoints``; returns per-step records."""
    route = list(waypoints) * laps
    out = world.reset("env1", seed=world.seed, start_pose=START)
    records = [(out.state, (START[0], START[1], START[2]), out.frame.odom)]
    x, y, th = START
    for _ in range(max_steps):
        if not route:
            break
        gx, gy = route[0]
        if math.hypot(gx - x, gy - y) < 0.15:
            route.pop(0)
            continue
        err = (math.atan2(gy - y, gx - x) - th + math.pi) % (2 * math.pi) - math.pi
        v = 0.3 if abs(err) < 0.5 else 0.05
        step = world.step(v, float(np.clip(2.0 * err, -1.0, 1.0)))
        assert not step.frame.collided, "the loop route must be collision-free"
        x, y, th = step.truth.x_m, step.truth.y_m, step.truth.theta_rad
        records.append((step.state, (x, y, th), step.frame.odom))
    assert not route, "did not finish the route"
    return records


@pytest.fixture(scope="module")
def loop_run():
    cfg = config_mod.load(environ={})
    world = InProcessWorld(cfg)
    world.seed = 5
    records = follow(world, LOOP, laps=2)
    grid = world.slam.slam.grid_cells().copy()
    info = world.slam.slam.grid_info()
    world.close()
    return records, grid, info


def _xy_err(a, b):
    return math.hypot(a[0] - b[0], a[1] - b[1])


def test_slam_trajectory_error_is_at_most_half_the_odometry_error(loop_run):
    records, _, _ = loop_run
    slam = np.array([_xy_err((s.x_m, s.y_m), t) for s, t, _ in records])
    odom = np.array([_xy_err(o, t) for _, t, o in records])
    ate_slam, ate_odom = np.sqrt(np.mean(slam**2)), np.sqrt(np.mean(odom**2))
    assert ate_odom > 0.05, "the default odometry noise should drift over two laps"
    assert ate_slam <= 0.5 * ate_odom, (ate_slam, ate_odom)


def test_d_optimality_drops_when_a_loop_closes(loop_run):
    records, _, _ = loop_run
    closures = [i for i in range(1, len(records)) if records[i][0].loop_closures > records[i - 1][0].loop_closures]
    assert closures, "two laps around a block must close a loop"
    drops = [records[i][0].d_opt < records[i - 1][0].d_opt for i in closures]
    assert any(drops)
    i = closures[-1]
    assert records[i][0].d_opt < records[i - 1][0].d_opt


def test_grid_agrees_with_the_true_map(loop_run):
    _, cells, info = loop_run
    truth = load_map("env1")
    rows, cols = np.nonzero(cells >= 0)
    xs = info.origin_x_m + (cols + 0.5) * info.resolution_m
    ys = info.origin_y_m + (rows + 0.5) * info.resolution_m
    tr = np.floor((ys - truth.origin_y_m) / truth.resolution_m).astype(int)
    tc = np.floor((xs - truth.origin_x_m) / truth.resolution_m).astype(int)
    inside = (tr >= 0) & (tr < truth.height) & (tc >= 0) & (tc < truth.width)
    assert inside.mean() > 0.99, "known cells outside the true map"
    rows, cols, tr, tc = rows[inside], cols[inside], tr[inside], tc[inside]
    slam_occ = cells[rows, cols] > 50
    true_occ = truth.solid[tr, tc]
    assert (slam_occ == true_occ).mean() >= 0.95

    from scipy.ndimage import binary_dilation

    near_true = binary_dilation(truth.solid, iterations=1)
    precision = near_true[tr[slam_occ], tc[slam_occ]].mean()
    # recall over the true wall surface the robot saw: true occupied cells next to cells the SLAM knows as free
    slam_occ_grid = np.zeros(truth.solid.shape, bool)
    slam_occ_grid[tr[slam_occ], tc[slam_occ]] = True
    seen_free = np.zeros(truth.solid.shape, bool)
    seen_free[tr[~slam_occ], tc[~slam_occ]] = True
    surface = truth.solid & binary_dilation(seen_free & ~truth.solid, iterations=1)
    recall = binary_dilation(slam_occ_grid, iterations=1)[surface].mean()
    assert precision >= 0.9 and recall >= 0.9, (precision, recall)


def test_covariance_is_honest_nees_between_1_and_6():
    cfg = config_mod.load(environ={})
    nees = []
    for seed in (1, 2, 3):
        world = InProcessWorld(cfg)
        world.seed = seed
        records = follow(world, LOOP, laps=1)
        world.close()
        for s, t, _ in records[10:]:
            e = np.array([s.x_m - t[0], s.y_m - t[1], (s.theta_rad - t[2] + math.pi) % (2 * math.pi) - math.pi])
            cov = np.array(s.cov).reshape(3, 3)
            nees.append(float(e @ np.linalg.solve(cov, e)))
    mean = float(np.mean(nees))
    assert 1.0 <= mean <= 6.0, mean
