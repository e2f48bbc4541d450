"""The benchmark's own measurements: the OS wake-up floor, the idle-poll reading, and the CPU accounting of the
lock-step figure against real services (figures are not asserted: speeds are the benchmark's to measure)."""

from __future__ import annotations

import math

from daslam import bench
from daslam.shared.config import load


def test_os_wakeup_round_trip_is_measured_between_two_processes():
    fig = bench.os_wakeup_rtt(rounds=200)
    assert set(fig) == {"os_wakeup_rtt_us"}
    assert math.isfinite(fig["os_wakeup_rtt_us"]) and fig["os_wakeup_rtt_us"] > 0


def test_cpu_idle_poll_reads_the_haltpoll_setting_or_none():
    value = bench.cpu_idle_poll_ns()["cpu_idle_poll_ns"]
    assert value is None or (isinstance(value, int) and value >= 0)


def test_lockstep_reports_cpu_per_step_of_every_process(tmp_path):
    cfg = load(environ={})
    res = bench.lockstep(cfg, 1, 60, tmp_path / "run")
    assert res["steps_per_s"] > 0
    cpu = res["cpu_us_per_step"]
    assert set(cpu) == {"router", "sim-w0", "slam-w0", "agent"}
    # every process of the pipeline works on every step: none can have used no CPU over 60 steps
    assert all(v > 0 for v in cpu.values()), cpu
