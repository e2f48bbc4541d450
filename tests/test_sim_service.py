"""Integration: a real router and a real simulator process over Zenoh."""

from __future__ import annotations

import signal
import threading
import time

import pytest
import zenoh

from daslam.agent.world_client import WorldClient
from daslam.shared import keys
from daslam.shared import messages as msg

pytestmark = pytest.mark.integration


@pytest.fixture()
def sim_client(launch, session, cfg):
    launch.wait_ready([launch.service("sim")])
    client = WorldClient(session, cfg.world, with_slam=False, timeout_s=10.0)
    client.wait_ready()
    yield client
    client.close()


def test_reset_then_200_lockstep_steps_in_order(sim_client, session, cfg):
    frames = []
    sub = session.declare_subscriber(keys.sim_frame(cfg.world), lambda s: frames.append(s.payload.to_bytes()))
    reset = sim_client.reset("env1", seed=3)
    assert reset.sim.ok and reset.frame.seq == 0 and reset.frame.geometry.beams == 360
    observable = msg.unpack_mask(reset.sim.observable, reset.sim.grid)
    assert observable.sum() > 1000
    for i in range(1, 201):
        out = sim_client.step(*((0.05, 0.3) if i % 20 < 6 else (0.5, 0.0)))
        assert out.frame.seq == i and out.truth.seq == i and out.frame.episode == sim_client.episode
        if out.frame.collided:
            break
    sub.undeclare()
    seqs = [msg.decode(f, msg.Frame).seq for f in frames]
    assert seqs == list(range(1, len(seqs) + 1)) and len(seqs) >= 20  # every frame, in order
    assert out.frame.sim_time_s == pytest.approx(0.1 * out.frame.seq)


def test_seeded_runs_reproduce_exactly(sim_client):
    def run():
        sim_client.reset("env2", seed=11, start_index=1)
        outs = [sim_client.step(0.5 if k % 7 else 0.05, 0.0 if k % 7 else 0.3) for k in range(40)]
        return [(o.frame.ranges, o.frame.odom, o.truth.x_m, o.truth.y_m) for o in outs]

    assert run() == run()


def test_garbage_and_bad_commands_are_rejected_and_the_sim_stays_up(sim_client, session, cfg):
    sim_client.reset("env1", seed=0)
    pub = session.declare_publisher(keys.sim_cmd(cfg.world), congestion_control=zenoh.CongestionControl.BLOCK)
    pub.put(b"\x00garbage\xff" * 10)
    pub.put(b"")
    pub.put(msg.encode(msg.Cmd(episode=sim_client.episode - 1, seq=1, v_mps=0.5, w_radps=0.0)))  # stale
    pub.put(msg.encode(msg.Cmd(episode=sim_client.episode, seq=1, v_mps=9.0, w_radps=0.0)))  # out of range
    pub.put(msg.encode(msg.Cmd(episode=sim_client.episode, seq=1, v_mps=float("nan"), w_radps=0.0)))
    pub.undeclare()
    out = sim_client.step(0.5, 0.0)  # the sim still answers the next good command, and only that one
    assert out.frame.seq == 1 and out.frame.v_mps == 0.5


def test_reset_with_a_bad_map_is_refused_with_the_reason(sim_client):
    with pytest.raises(ValueError, match="no-such-map"):
        sim_client.reset("no-such-map", seed=0)
    assert sim_client.reset("env1", seed=0).sim.ok  # and the sim is still usable


def test_free_running_mode_advances_on_its_own(launch, session, cfg):
    launch.wait_ready([launch.service("sim", extra=["--mode", "free"])])
    client = WorldClient(session, cfg.world, with_slam=False, timeout_s=10.0)
    client.wait_ready()
    frames, five = [], threading.Event()

    def on_frame(sample):
        frames.append(msg.decode(sample.payload.to_bytes(), msg.Frame))
        if len(frames) >= 5:
            five.set()

    sub = session.declare_subscriber(keys.sim_frame(cfg.world), on_frame)
    client.reset("env1", seed=0)
    assert five.wait(10.0), "free-running sim sent fewer than 5 frames in 10 s"
    sub.undeclare()
    client.close()
    assert len(frames) >= 5 and [f.seq for f in frames[:5]] == [1, 2, 3, 4, 5]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_services_exit_promptly_on_signals(launch, sig):
    proc = launch.service("sim")
    launch.wait_ready([proc])
    t0 = time.monotonic()
    proc.popen.send_signal(sig)
    code = proc.popen.wait(timeout=10)
    assert time.monotonic() - t0 < 10 and code == 0
    router = next(p for p in launch.procs if p.name == "router")
    router.popen.send_signal(sig)
    assert router.popen.wait(timeout=10) == 0
