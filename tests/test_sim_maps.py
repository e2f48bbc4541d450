"""The simulator runs on maps made by other tools; unknown cells are solid for beams and for the robot."""

from __future__ import annotations

import math

import numpy as np

from daslam.maps import load_map
from daslam.shared import config as config_mod
from daslam.shared import messages as msg
from daslam.sim.main import Simulator

from conftest import shared_data


def test_sim_drives_on_the_navigation2_sandbox_map():
    path = shared_data("maps", "tb3_sandbox.yaml")
    sim = Simulator(config_mod.load(environ={}))
    reply = sim.handle_reset(msg.SimReset(episode=1, map=str(path), seed=0))
    assert reply.ok, reply.error
    assert reply.grid.width == 384 and reply.grid.height == 384
    m = load_map(path)
    observable = msg.unpack_mask(reply.observable, reply.grid)
    assert observable.sum() > 0 and not (observable & m.unknown).any()
    assert m.unknown.any() and np.array_equal(sim.world.solid, m.occupied | m.unknown)  # unknown is solid
    for seq in range(1, 51):
        frame, truth = sim.step(0.05, 0.3, seq)  # a slow circle near the default start (most clearance)
        assert not frame.collided
    ranges = frame.ranges_array()
    assert ranges.shape == (360,) and np.isfinite(ranges).any()
    sim.close()


def test_unknown_cells_stop_beams_and_the_robot():
    cfg = config_mod.load(environ={})
    sim = Simulator(cfg)
    solid = np.zeros((60, 60), bool)
    solid[[0, -1], :] = True
    solid[:, [0, -1]] = True
    unknown_band = np.zeros_like(solid)
    unknown_band[:, 40:] = True  # everything right of x = 2.0 m is unknown
    sim.world.load(solid | unknown_band, 0.05, (0.0, 0.0))
    sim.world.reset((1.5, 1.5, 0.0), np.random.default_rng(0))
    ahead = sim.world.lidar.true_ranges(sim.world.solid, 0.05, sim.world.origin, sim.world.pose)[0]
    assert math.isclose(ahead, 0.5, abs_tol=1e-9)  # the beam stops at the unknown region's edge
    for _ in range(20):
        result = sim.world.step(0.5, 0.0, np.random.default_rng(1))
        if result.collided:
            break
    assert result.collided and sim.world.pose[0] <= 2.0 - 0.12 + 1e-3  # the robot cannot enter unknown space
    sim.close()
