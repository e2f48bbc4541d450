"""Start and stop daslam processes: the router and each world's services, ready when their tokens are alive.

Used by the CLI (``daslam run`` starts what it needs) and by the integration tests, so both exercise the same code.
Processes run in their own session (process group); stopping escalates SIGINT, SIGTERM, SIGKILL with deadlines.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from daslam.shared import keys
from daslam.shared.config import DaslamConfig, write_resolved
from daslam.shared.transport import ServiceUnavailable, open_session, wait_alive


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on a port the OS says is free now (tests never share the default 7447)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log_path: Path
    token: str

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, grace_s: float = 5.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL to the process group; returns the exit code."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.popen.poll() is not None:
                break
            try:
                os.killpg(self.popen.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.popen.wait(grace_s)
            except subprocess.TimeoutExpired:
                continue
        return self.popen.poll()


@dataclass
class Launch:
    """A set of daslam processes sharing one config and run folder."""

    cfg: DaslamConfig
    run_dir: Path
    procs: list[Proc] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.config_path = write_resolved(self.cfg, self.run_dir)

    @property
    def endpoint(self) -> str:
        return self.cfg.zenoh.router_endpoint

    def _spawn(self, name: str, args: list[str], token: str) -> Proc:
        log_path = self.run_dir / f"{name}.log"
        with open(log_path, "ab") as log:
            popen = subprocess.Popen([sys.executable, "-m", "daslam", *args], stdout=log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        proc = Proc(name, popen, log_path, token)
        self.procs.append(proc)
        return proc

    def router(self) -> Proc:
        return self._spawn("router", ["router", "--endpoint", self.endpoint], keys.alive("_", keys.ROUTER))

    def service(self, service: str, world: str | None = None, extra: list[str] | None = None) -> Proc:
        world = world or self.cfg.world
        return self._spawn(f"{service}-{world}", [service, "--config", str(self.config_path), "--world", world,
                                                  *(extra or [])], keys.alive(world, service))

    def wait_ready(self, procs: list[Proc] | None = None, timeout_s: float | None = None) -> None:
        """Wait for the liveliness tokens of ``procs`` (default: all); a process that dies first is named."""
        procs = procs or self.procs
        timeout_s = timeout_s or self.cfg.zenoh.wait_timeout_s
        deadline = time.monotonic() + timeout_s
        session = self._connect(deadline, procs)
        try:
            pending = [p for p in procs if p.name != "router"]
            while pending:
                dead = [p for p in pending if not p.alive()]
                if dead:
                    raise ServiceUnavailable(self._died(dead[0]))
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ServiceUnavailable(f"{pending[0].name} not ready after {timeout_s:.0f} s "
                                             f"(log: {pending[0].log_path})")
                try:
                    wait_alive(session, [p.token for p in pending], min(left, 1.0))
                    pending = []
                except ServiceUnavailable:
                    continue
        finally:
            session.close()

    def _connect(self, deadline: float, procs: list[Proc]) -> zenoh.Session:
        router = next((p for p in procs if p.name == "router"), None)
        while True:
            if router is not None and not router.alive():
                raise ServiceUnavailable(self._died(router))
            try:
                return open_session(self.endpoint, lease_ms=self.cfg.zenoh.lease_ms)
            except ServiceUnavailable:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)  # the router's socket is not listening yet; retry until the deadline

    @staticmethod
    def _died(p: Proc) -> str:
        tail = p.log_path.read_text(errors="replace").strip().splitlines()[-5:]
        return f"{p.name} exited with code {p.popen.returncode} before it was ready; log {p.log_path}:\n" + "\n".join(tail)

    def stop(self) -> dict[str, int | None]:
        """Stop services first and the router last; returns exit codes by name."""
        codes = {}
        for p in sorted(self.procs, key=lambda p: p.name == "router"):
            codes[p.name] = p.stop()
        self.procs.clear()
        return codes

    def __enter__(self) -> "Launch":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
