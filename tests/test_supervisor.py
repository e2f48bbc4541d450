"""``daslam up | status | down`` with real supervisord, router and worlds; a killed sim comes back."""

from __future__ import annotations

import configparser
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from daslam import supervisor as sup
from daslam.agent.env import ActiveSlamEnv
from daslam.launch import free_endpoint
from daslam.shared import config as config_mod
from daslam.shared.transport import ServiceUnavailable, open_session


def daslam(*args: str, env: dict, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "daslam", *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


@pytest.fixture()
def state_env(tmp_path):
    """Environment with a private state folder, so tests never see (or stop) a user's `daslam up`."""
    env = {**os.environ, "DASLAM_STATE_DIR": str(tmp_path / "state"), "PYTHONUNBUFFERED": "1"}
    env.pop("DASLAM_CONFIG", None)
    return env


def test_conf_has_one_program_per_process_with_restart_and_logs(tmp_path):
    cfg = config_mod.load(environ={})
    conf = sup.write_conf(cfg, tmp_path, tmp_path / "config.yaml", worlds=2)
    cp = configparser.RawConfigParser()
    cp.read(conf)
    progs = [s.split(":", 1)[1] for s in cp.sections() if s.startswith("program:")]
    assert progs == ["router", "sim-w0", "slam-w0", "sim-w1", "slam-w1"]
    for p in progs:
        sec = cp[f"program:{p}"]
        assert sec["autorestart"] == "true" and int(sec["startretries"]) >= 1
        assert sec["stdout_logfile"] == str(tmp_path / f"{p}.log")
    assert cp["unix_http_server"]["file"] == str(tmp_path / "supervisor.sock")
    assert cp["supervisord"]["nodaemon"] == "true"
    assert "--world w1" in cp["program:slam-w1"]["command"]


def test_status_and_down_without_an_up_say_so_and_fail(state_env):
    for cmd in (["status"], ["status", "--json"], ["down"]):
        res = daslam(*cmd, env=state_env)
        assert res.returncode == 1, res
        assert "no `daslam up` is running" in res.stderr


class UpProcess:
    """`daslam up` as a child; its stdout lines arrive on a queue (read by a thread) so waits have deadlines."""

    def __init__(self, args: list[str], env: dict):
        self.proc = subprocess.Popen([sys.executable, "-m", "daslam", "up", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
        self.lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def wait_for(self, text: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self.lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                raise AssertionError(f"no {text!r} from `daslam up` in {timeout_s} s; got: {''.join(self.output)}")
            if line is None:
                raise AssertionError(f"`daslam up` exited ({self.proc.wait()}) before {text!r}: {''.join(self.output)}")
            self.output.append(line)
            if text in line:
                return line

    def stop(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                continue


@pytest.mark.integration
def test_up_status_kill_restart_reset_down(state_env, tmp_path):
    endpoint = free_endpoint()
    run_dir = tmp_path / "up"
    up = UpProcess(["--worlds", "1", "--router", endpoint, "--out", str(run_dir)], state_env)
    try:
        up.wait_for("ready", 90)
        assert (run_dir / "supervisord.conf").is_file() and (run_dir / "supervisor.sock").exists()

        # a second `up` with the same state folder refuses to start
        second = daslam("up", "--router", free_endpoint(), "--out", str(tmp_path / "up2"), env=state_env)
        assert second.returncode == 1 and "already running" in second.stderr

        res = daslam("status", "--json", env=state_env)
        assert res.returncode == 0, res.stderr
        st = json.loads(res.stdout)
        procs = {p["name"]: p for p in st["processes"]}
        assert set(procs) == {"router", "sim-w0", "slam-w0"}
        assert all(p["state"] == "RUNNING" and p["pid"] for p in procs.values())
        assert st["endpoint"] == endpoint and Path(st["run_dir"]) == run_dir.resolve()
        for name in procs:
            assert (run_dir / f"{name}.log").is_file()

        cfg = config_mod.load(overrides={"zenoh": {"router_endpoint": endpoint, "wait_timeout_s": 60.0}}, environ={})
        env = ActiveSlamEnv(router=endpoint, world="w0", map="env1", config=cfg)
        try:
            env.reset(seed=0)
            for _ in range(5):
                env.step(0)
            # SIGKILL the sim mid-episode: the env names it at once, supervisord restarts it, the next reset works
            os.kill(procs["sim-w0"]["pid"], signal.SIGKILL)
            t0 = time.monotonic()
            with pytest.raises(ServiceUnavailable, match="sim"):
                for _ in range(200):
                    env.step(1)
            assert time.monotonic() - t0 < 5, "a dead sim is reported by its lost token, not a step timeout"
            with pytest.raises(Exception, match="reset"):
                env.step(0)
            obs, info = env.reset(seed=1)  # waits (with a deadline) for the restarted sim's token
            assert obs in env.observation_space and info["steps"] == 0
            env.step(0)
        finally:
            env.close()
        st = json.loads(daslam("status", "--json", env=state_env).stdout)
        sim = next(p for p in st["processes"] if p["name"] == "sim-w0")
        # its token is back, so it serves; supervisord says RUNNING once it has been up for startsecs
        assert sim["state"] in ("STARTING", "RUNNING") and sim["pid"] != procs["sim-w0"]["pid"]

        res = daslam("down", env=state_env)
        assert res.returncode == 0, res.stderr
        assert up.proc.wait(30) == 0
        up.wait_for("stopped", 5)
        assert not (tmp_path / "state" / "active.json").exists()
        assert daslam("status", env=state_env).returncode == 1
        with pytest.raises(ServiceUnavailable):  # nothing is left behind: no router answers
            open_session(endpoint).close()
    finally:
        up.stop()


@pytest.mark.integration
def test_sigterm_stops_up_and_everything(state_env, tmp_path):
    up = UpProcess(["--worlds", "1", "--router", free_endpoint(), "--out", str(tmp_path / "up")], state_env)
    try:
        up.wait_for("ready", 90)
        pids = [p["pid"] for p in json.loads(daslam("status", "--json", env=state_env).stdout)["processes"]]
        up.proc.send_signal(signal.SIGTERM)
        assert up.proc.wait(40) == 0
        for pid in pids:
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
    finally:
        up.stop()
