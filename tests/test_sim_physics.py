"""Simulator physics: LiDAR against analytic walls and pybullet's rays, collision threshold, odometry noise."""

import math

import numpy as np
import pytest

from daslam.shared.config import OdomConfig, SimConfig
from daslam.sim.kinematics import Odometry, integrate, relative
from daslam.sim.world import World, merge_boxes

RES = 0.05


def box_room(width_cells=80, height_cells=60, wall=2):
    solid = np.zeros((height_cells, width_cells), bool)
    solid[:wall], solid[-wall:], solid[:, :wall], solid[:, -wall:] = True, True, True, True
    return solid


@pytest.fixture()
def world():
    cfg = SimConfig(lidar={"range_noise_sd_m": 0.0})
    w = World(cfg)
    w.load(box_room(), RES, (0.0, 0.0))
    yield w
    w.close()


def test_merge_boxes_covers_exactly_the_solid_cells():
    rng = np.random.default_rng(1)
    solid = rng.random((40, 50)) > 0.7
    cover = np.zeros_like(solid, dtype=int)
    for r0, c0, nr, nc in merge_boxes(solid):
        cover[r0 : r0 + nr, c0 : c0 + nc] += 1
    np.testing.assert_array_equal(cover, solid.astype(int))  # every solid cell once, nothing else
    assert len(merge_boxes(box_room())) <= 4


def test_beam_range_matches_analytic_wall_distance(world):
    # inner face of the right wall is at x = (80 - 2) * 0.05 = 3.9 m; robot at x = 1.0 -> 2.9 m straight ahead
    pose = (1.0, 1.5, 0.0)
    ranges = world.lidar.true_ranges(world.solid, RES, world.origin, pose)
    assert ranges[0] == pytest.approx(2.9, abs=1e-9)
    # a beam 20 degrees up still hits the right wall: 2.9 / cos(20 deg)
    i = 20
    assert ranges[i] == pytest.approx(2.9 / math.cos(math.radians(i)), abs=1e-9)
    # left wall face at x = 0.1 -> 0.9 m behind
    assert ranges[180] == pytest.approx(0.9, abs=1e-9)
    # beyond max range: a beam to the far corner region exceeds 3.5 m only if no wall within; bottom wall at y=0.1
    assert ranges[270] == pytest.approx(1.4, abs=1e-9)


def test_out_of_range_beams_read_inf_and_noise_is_clipped(world):
    w = World(SimConfig(lidar={"range_noise_sd_m": 0.5, "range_max_m": 1.0}))
    w.load(box_room(), RES, (0.0, 0.0))
    w.reset((1.0, 1.0, 0.0), np.random.default_rng(0))
    scan = w.scan(np.random.default_rng(0))
    true = w.lidar.true_ranges(w.solid, RES, w.origin, w.pose)
    assert np.all(np.isinf(scan[np.isinf(true)]))
    finite = scan[np.isfinite(scan)]
    assert finite.size > 0 and finite.min() >= 0.12 and finite.max() <= 1.0
    w.close()


def test_caster_agrees_with_pybullet_rays():
    rng = np.random.default_rng(7)
    solid = box_room(100, 100)
    solid[rng.integers(5, 95, 60), rng.integers(5, 95, 60)] = True
    solid[40:45, 20:70] = True
    w = World(SimConfig(lidar={"range_noise_sd_m": 0.0}))
    w.load(solid, RES, (-1.0, 2.0))
    for _ in range(20):
        pose = (rng.uniform(-0.7, 3.7), rng.uniform(2.3, 6.7), rng.uniform(-math.pi, math.pi))
        if w.inside_solid(pose):
            continue
        ours = w.lidar.true_ranges(w.solid, RES, w.origin, pose)
        theirs = w.ray_test(pose, w.lidar.offsets, w.cfg.lidar.range_max_m)
        np.testing.assert_array_equal(np.isfinite(ours), np.isfinite(theirs))
        both = np.isfinite(ours)
        np.testing.assert_allclose(ours[both], theirs[both], atol=1e-6)
    w.close()


def test_collision_exactly_at_threshold(world):
    # the left wall's face is at x = 0.1: clearance = x - 0.1
    assert world.clearance((0.1 + 0.12 + 1e-4, 1.5, 0.0)) >= 0.12
    assert world.clearance((0.1 + 0.12 - 1e-4, 1.5, 0.0)) < 0.12
    rng = np.random.default_rng(0)
    world.reset((0.5, 1.5, math.pi), rng)  # facing the left wall, 0.4 m from it
    results = [world.step(0.5, 0.0, rng) for _ in range(10)]
    hit = next(i for i, r in enumerate(results) if r.collided)
    # 0.4 - 0.12 = 0.28 m of travel at 0.05 m per step: steps 0-4 are free, step 5 reaches the threshold
    assert hit == 5
    assert world.pose[0] == pytest.approx(0.22, abs=1e-3)  # stopped at the contact point, not inside
    assert world.clearance(world.pose) == pytest.approx(0.12, abs=1e-3)
    # turning in place away from the wall is not a collision
    assert not world.step(0.0, 0.3, rng).collided


def test_kinematics_arcs_and_lines():
    assert integrate((0, 0, 0), 0.5, 0.0, 0.1) == pytest.approx((0.05, 0.0, 0.0))
    # a full circle of radius 1 m returns to the start
    pose = (0.0, 0.0, 0.0)
    for _ in range(100):
        pose = integrate(pose, 2 * math.pi / 10, 2 * math.pi / 10, 0.1)
    assert pose == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_odometry_error_grows_with_distance_as_configured():
    cfg = OdomConfig(trans_sd_m_per_sqrt_m=0.05, heading_sd_rad_per_sqrt_m=0.0, heading_sd_rad_per_sqrt_rad=0.0)
    rng = np.random.default_rng(42)
    errors = {1.0: [], 4.0: []}
    for dist in errors:
        steps = int(dist / 0.05)
        for _ in range(400):
            odo = Odometry(cfg.trans_sd_m_per_sqrt_m, 0.0, 0.0)
            odo.reset((0.0, 0.0, 0.0))
            true = (0.0, 0.0, 0.0)
            for _ in range(steps):
                nxt = integrate(true, 0.5, 0.0, 0.1)
                odo.update(true, nxt, rng)
                true = nxt
            errors[dist].append(relative(true, odo.pose)[0])
    sd1, sd4 = np.std(errors[1.0]), np.std(errors[4.0])
    assert sd1 == pytest.approx(0.05 * 1.0, rel=0.15)
    assert sd4 == pytest.approx(0.05 * 2.0, rel=0.15)  # sd grows like sqrt(distance)
    assert abs(np.mean(errors[4.0])) < 3 * sd4 / math.sqrt(400)  # unbiased


def test_heading_noise_from_turning():
    rng = np.random.default_rng(3)
    finals = []
    for _ in range(400):
        odo = Odometry(0.0, 0.0, 0.1)
        true = (0.0, 0.0, 0.0)
        odo.reset(true)
        for _ in range(10):  # 10 x 0.1 rad = 1 rad of turning
            nxt = integrate(true, 0.0, 1.0, 0.1)
            odo.update(true, nxt, rng)
            true = nxt
        finals.append(relative(true, odo.pose)[2])
    assert np.std(finals) == pytest.approx(0.1, rel=0.15)
