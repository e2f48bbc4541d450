"""Commands that start their own services stop them when they are interrupted (SIGINT or SIGTERM)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from daslam.launch import free_endpoint
from daslam.shared import keys
from daslam.shared.transport import open_session, wait_alive

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_command_stops_the_services_it_started(tmp_path, sig):
    endpoint = free_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "daslam", "drive", "--seconds", "100000", "--out",
                             str(tmp_path / "run"), "--set", f"zenoh.router_endpoint={endpoint}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while True:  # the router is started by the command: connect once it listens
            try:
                session = open_session(endpoint)
                break
            except Exception:
                assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read().decode()
        with session:
            wait_alive(session, [keys.alive("w0", keys.SIM)], 60.0)
        children = psutil.Process(proc.pid).children(recursive=True)
        assert children, "the command started no services"
        proc.send_signal(sig)
        assert proc.wait(timeout=30) != 0  # interrupted, not finished
        gone, alive = psutil.wait_procs(children, timeout=15)
        assert not alive, f"services left running: {[p.cmdline() for p in alive]}"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
