"""Integration: router + sim + slam as real processes, a seeded lock-step run, resets that really clear the map."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh

from daslam.agent.world_client import WorldClient
from daslam.shared import keys
from daslam.shared import messages as msg
from daslam.shared.transport import wait_queryable

pytestmark = pytest.mark.integration


@pytest.fixture()
def world(launch, session, cfg):
    launch.wait_ready([launch.service("sim"), launch.service("slam")])
    client = WorldClient(session, cfg.world, with_slam=True, timeout_s=20.0)
    client.wait_ready()
    yield client
    client.close()


def grid_now(session, world_id: str) -> msg.Grid:
    querier = session.declare_querier(keys.slam_grid_query(world_id), timeout=10.0)
    try:
        wait_queryable(querier, "slam grid", 10.0)
        reply = next(iter(querier.get()))
        return msg.decode(reply.ok.payload.to_bytes(), msg.Grid)
    finally:
        querier.undeclare()


def drive(client: WorldClient, steps: int):
    states = []
    for i in range(steps):
        out = client.step(*((0.05, 0.3) if i % 30 < 8 else (0.3, 0.0)))
        assert out.state.seq == out.frame.seq == i + 1 and out.state.episode == client.episode
        states.append(out.state)
        if out.frame.collided:
            break
    return states


def test_state_per_frame_in_order_and_reset_clears_the_map(world, session, cfg):
    reset = world.reset("env1", seed=2, start_index=0)
    assert reset.state.seq == 0 and reset.state.keyframes == 1
    first_known = reset.state.completeness
    states = drive(world, 150)
    assert len(states) >= 40
    assert states[-1].completeness > first_known and states[-1].keyframes > 3
    assert all(s.status == "ok" for s in states), {s.status for s in states}
    grid = grid_now(session, cfg.world)
    assert grid.episode == world.episode and (grid.cells_array() >= 0).sum() > 500

    # a new episode on another map starts from nothing: no keyframes of the old one, a fresh grid
    again = world.reset("env2", seed=3, start_index=1)
    assert again.state.keyframes == 1 and again.state.loop_closures == 0
    assert again.state.completeness < states[-1].completeness
    fresh = grid_now(session, cfg.world)
    assert (fresh.cells_array() >= 0).sum() < (grid.cells_array() >= 0).sum()
    assert drive(world, 5)[-1].seq == 5


def test_seeded_lockstep_runs_reproduce(world):
    def run():
        world.reset("env1", seed=9, start_index=2)
        return [(s.x_m, s.y_m, s.theta_rad, s.completeness) for s in drive(world, 60)]

    assert run() == run()


def test_frames_of_an_old_episode_are_ignored(world, session, cfg):
    world.reset("env1", seed=1)
    drive(world, 3)
    old = world.episode
    world.reset("env1", seed=1)
    stale = msg.Frame(episode=old, seq=4, sim_time_s=0.4, odom_x_m=0.0, odom_y_m=0.0, odom_theta_rad=0.0, v_mps=0.0,
                      w_radps=0.0, collided=False, geometry=msg.ScanGeometry(0.0, np.pi / 180, 0.12, 3.5, 360),
                      ranges=msg.f32_bytes(np.full(360, 1.0)))
    pub = session.declare_publisher(keys.sim_frame(cfg.world), congestion_control=zenoh.CongestionControl.BLOCK)
    pub.put(msg.encode(stale))
    pub.put(b"not a frame")
    pub.undeclare()
    states = drive(world, 3)
    assert states[-1].rejected_frames >= 1 and states[-1].keyframes >= 1
