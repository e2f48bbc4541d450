"""``daslam up | status | down``: the router and K worlds under supervisord, and finding them again.

``daslam up --worlds K`` writes ``supervisord.conf`` into its run folder (``runs/up-<time>/`` unless ``--out``) with one
program per process (``router``, ``sim-w0``, ``slam-w0``, ... ``slam-w{K-1}``), each with ``autorestart``,
``startretries`` and its own log file in the run folder, and a unix control socket ``supervisor.sock`` there. It runs
supervisord in the foreground (``-n``), waits for every liveliness token (with a deadline), prints ``ready``, and
stops everything on Ctrl-C or SIGTERM.

``daslam status`` and ``daslam down`` find the running ``up`` through the *state file* ``active.json`` in the state
folder: ``$DASLAM_STATE_DIR`` if set, else ``$XDG_RUNTIME_DIR/daslam``, else ``/tmp/daslam-<uid>``. It records the run
folder, the control socket, the router endpoint and the worlds; it is removed when ``up`` exits. A state file whose
socket does not answer is stale and ignored. One ``up`` per state folder at a time.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
import xmlrpc.client
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from daslam.shared import keys
from daslam.shared.config import DaslamConfig, write_resolved
from daslam.shared.transport import ServiceUnavailable, open_session, wait_alive

STATE_FILE = "active.json"
SOCKET = "supervisor.sock"
CONF = "supervisord.conf"


class SupervisorError(RuntimeError):
    """No ``up`` running, one already running, or supervisord failing; the text says which and what to do."""


# --- the state file ------------------------------------------------------------------------------------------
def state_dir() -> Path:
    """Where ``up`` records itself: ``$DASLAM_STATE_DIR``, ``$XDG_RUNTIME_DIR/daslam`` or ``/tmp/daslam-<uid>``."""
    if os.environ.get("DASLAM_STATE_DIR"):
        return Path(os.environ["DASLAM_STATE_DIR"])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "daslam"
    return Path(f"/tmp/daslam-{os.getuid()}")


def state_path() -> Path:
    return state_dir() / STATE_FILE


def world_ids(n: int) -> list[str]:
    return [f"w{i}" for i in range(n)]


def programs(worlds: int) -> list[tuple[str, str, str]]:
    """``(program name, service, world)`` of a deployment: the router, then sim and slam per world."""
    progs = [("router", keys.ROUTER, "_")]
    for w in world_ids(worlds):
        progs += [(f"sim-{w}", keys.SIM, w), (f"slam-{w}", keys.SLAM, w)]
    return progs


def tokens(worlds: int) -> list[str]:
    return [keys.alive(world, service) for _, service, world in programs(worlds)]


class _UnixConnection(http.client.HTTPConnection):
    def __init__(self, path: str, timeout_s: float):
        super().__init__("localhost", timeout=timeout_s)
        self._path = path

    def connect(self) -> None:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(self.timeout)
        sock.connect(self._path)
        self.sock = sock


class _UnixTransport(xmlrpc.client.Transport):
    """XML-RPC over supervisord's unix socket, every call bounded by a timeout (supervisor's own has none)."""

    def __init__(self, path: str, timeout_s: float):
        super().__init__()
        self._path, self._timeout_s = path, timeout_s

    def make_connection(self, host):
        return _UnixConnection(self._path, self._timeout_s)


def _rpc(socket_path: str | Path, timeout_s: float = 5.0):
    """An XML-RPC proxy to supervisord over its unix socket."""
    return xmlrpc.client.ServerProxy("http://localhost", transport=_UnixTransport(str(socket_path), timeout_s))


def _answers(socket_path: str | Path) -> bool:
    if not Path(socket_path).exists():
        return False
    try:
        _rpc(socket_path).supervisor.getState()
        return True
    except (OSError, xmlrpc.client.Fault, xmlrpc.client.ProtocolError):
        return False


def find_active() -> dict | None:
    """The record of the running ``up`` (its socket answers), or None."""
    path = state_path()
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and _answers(rec.get("socket", "")) else None


def require_active() -> dict:
    rec = find_active()
    if rec is None:
        raise SupervisorError(f"no `daslam up` is running (no live record in {state_path()}); start one with "
                              "`daslam up`")
    return rec


# --- supervisord.conf ----------------------------------------------------------------------------------------
def _esc(s: str | Path) -> str:
    return str(s).replace("%", "%%")


def write_conf(cfg: DaslamConfig, run_dir: Path, config_path: Path, worlds: int, sock: Path | None = None) -> Path:
    """Write ``supervisord.conf`` for the router and ``worlds`` worlds into ``run_dir``."""
    sock = sock or run_dir / SOCKET
    sup = cfg.supervisor
    py = shlex.quote(sys.executable)
    cfg_arg = shlex.quote(str(config_path))
    lines = [
        "; generated by `daslam up`; one program per process, one log file each",
        "[unix_http_server]",
        f"file={_esc(sock)}",
        "chmod=0700",
        "",
        "[supervisord]",
        f"logfile={_esc(run_dir / 'supervisord.log')}",
        f"pidfile={_esc(run_dir / 'supervisord.pid')}",
        f"childlogdir={_esc(run_dir)}",
        "nodaemon=true",
        "silent=true",
        f"directory={_esc(Path.cwd())}",
        "identifier=daslam",
        "",
        "[rpcinterface:supervisor]",
        "supervisor.rpcinterface_factory = supervisor.rpcinterface:make_main_rpcinterface",
        "",
        "[supervisorctl]",
        f"serverurl=unix://{_esc(sock)}",
        "",
    ]
    for name, service, world in programs(worlds):
        if service == keys.ROUTER:
            args = f"router --endpoint {shlex.quote(cfg.zenoh.router_endpoint)} --config {cfg_arg}"
        else:
            args = f"{service} --config {cfg_arg} --world {world}"
        lines += [
            f"[program:{name}]",
            f"command={_esc(py)} -m daslam {_esc(args)}",
            f"directory={_esc(Path.cwd())}",
            f"priority={10 if service == keys.ROUTER else 20}",
            "autostart=true",
            "autorestart=true",
            f"startretries={sup.startretries}",
            f"startsecs={sup.startsecs}",
            "stopsignal=INT",
            f"stopwaitsecs={sup.stopwaitsecs}",
            "stopasgroup=true",
            "killasgroup=true",
            "redirect_stderr=true",
            f"stdout_logfile={_esc(run_dir / f'{name}.log')}",
            "stdout_logfile_maxbytes=20MB",
            "stdout_logfile_backups=2",
            'environment=PYTHONUNBUFFERED="1"',
            "",
        ]
    conf = run_dir / CONF
    conf.write_text("\n".join(lines))
    return conf


# --- up ------------------------------------------------------------------------------------------------------
@dataclass
class Up:
    """One ``daslam up``: supervisord in the foreground over the router and ``worlds`` worlds."""

    cfg: DaslamConfig
    run_dir: Path
    worlds: int

    def __post_init__(self) -> None:
        self.run_dir = self.run_dir.resolve()
        self.socket = self.run_dir / SOCKET
        if len(str(self.socket)) > 100:  # AF_UNIX paths are limited to 108 bytes: fall back to the state folder
            self.socket = state_dir() / f"supervisor-{os.getpid()}.sock"
        self.proc: subprocess.Popen | None = None
        self.interrupted = threading.Event()  # set by Ctrl-C/SIGTERM: readiness waits give up at once

    def start(self) -> None:
        active = find_active()
        if active is not None:
            raise SupervisorError(f"a `daslam up` is already running (run folder {active['run_dir']}, router "
                                  f"{active['endpoint']}); stop it with `daslam down` or set DASLAM_STATE_DIR")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        config_path = write_resolved(self.cfg, self.run_dir)
        state_dir().mkdir(parents=True, exist_ok=True)
        conf = write_conf(self.cfg, self.run_dir, config_path, self.worlds, self.socket)
        with contextlib.suppress(FileNotFoundError):
            self.socket.unlink()
        out = open(self.run_dir / "supervisord.out", "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "supervisor.supervisord", "-n", "-c", str(conf)],
                                     stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        out.close()
        state_dir().mkdir(parents=True, exist_ok=True)
        record = {"run_dir": str(self.run_dir), "socket": str(self.socket), "conf": str(conf),
                  "endpoint": self.cfg.zenoh.router_endpoint, "worlds": self.worlds, "up_pid": os.getpid(),
                  "supervisord_pid": self.proc.pid, "started": datetime.now().isoformat(timespec="seconds")}
        tmp = state_path().with_suffix(".tmp")
        tmp.write_text(json.dumps(record, indent=2))
        tmp.replace(state_path())

    def _check_supervisord(self) -> None:
        if self.interrupted.is_set():
            raise SupervisorError("interrupted before everything was ready; stopped")
        if self.proc is not None and self.proc.poll() is not None:
            tail = _tail(self.run_dir / "supervisord.out") or _tail(self.run_dir / "supervisord.log")
            raise SupervisorError(f"supervisord exited with code {self.proc.returncode}; see "
                                  f"{self.run_dir / 'supervisord.log'}:\n{tail}")

    def _fatal(self) -> str | None:
        """A program supervisord gave up on (FATAL), with its log tail, or None."""
        try:
            infos = _rpc(self.socket).supervisor.getAllProcessInfo()
        except (OSError, xmlrpc.client.Fault, xmlrpc.client.ProtocolError):
            return None
        for info in infos:
            if info["statename"] == "FATAL":
                log = self.run_dir / f"{info['name']}.log"
                return f"{info['name']} failed to start {self.cfg.supervisor.startretries + 1} times; {log}:\n" \
                       f"{_tail(log)}"
        return None

    def wait_ready(self, timeout_s: float | None = None) -> None:
        """Wait for every liveliness token; a supervisord or a program that fails first is named."""
        timeout_s = timeout_s or self.cfg.supervisor.ready_timeout_s
        deadline = time.monotonic() + timeout_s
        session = None
        while session is None:
            self._check_supervisord()
            try:
                session = open_session(self.cfg.zenoh.router_endpoint, lease_ms=self.cfg.zenoh.lease_ms)
            except ServiceUnavailable:
                if time.monotonic() > deadline:
                    raise ServiceUnavailable(f"router at {self.cfg.zenoh.router_endpoint} not reachable after "
                                             f"{timeout_s:.0f} s; log {self.run_dir / 'router.log'}:\n"
                                             f"{_tail(self.run_dir / 'router.log')}") from None
                time.sleep(0.2)  # the router's socket is not listening yet (bounded by the deadline)
        try:
            wanted = [t for t in tokens(self.worlds) if t != keys.alive("_", keys.ROUTER)]
            while True:
                self._check_supervisord()
                fatal = self._fatal()
                if fatal:
                    raise SupervisorError(fatal)
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(set(wanted) - _alive(session))
                    raise ServiceUnavailable(f"not ready after {timeout_s:.0f} s: no liveliness token for "
                                             f"{', '.join(missing)}; logs in {self.run_dir}")
                try:
                    wait_alive(session, wanted, min(left, 1.0))
                    return
                except ServiceUnavailable:
                    continue
        finally:
            session.close()

    def serve(self, stop: threading.Event) -> int:
        """Block until ``stop`` is set or supervisord exits (``daslam down``); returns supervisord's exit code."""
        while not stop.wait(0.5):
            if self.proc is None or self.proc.poll() is not None:
                break
        return self.stop()

    def stop(self) -> int:
        """Shut supervisord down (it stops every program, SIGINT then SIGKILL) and forget the state file."""
        code = 0
        if self.proc is not None:
            if self.proc.poll() is None:
                with contextlib.suppress(OSError):
                    self.proc.send_signal(signal.SIGTERM)
            grace = 2 * self.cfg.supervisor.stopwaitsecs + 5
            try:
                code = self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                code = self.proc.wait(5)
        with contextlib.suppress(OSError, ValueError):
            if json.loads(state_path().read_text()).get("up_pid") == os.getpid():
                state_path().unlink()
        return code or 0


def _alive(session) -> set[str]:
    from daslam.shared.transport import alive_services

    return alive_services(session)


def _tail(path: Path, n: int = 8) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").strip().splitlines()[-n:])
    except OSError:
        return ""


def up(cfg: DaslamConfig, worlds: int, run_dir: Path | None = None, timeout_s: float | None = None,
       echo=print) -> int:
    """The ``daslam up`` command: start, wait ready, print ``ready``, serve until Ctrl-C/SIGTERM/``down``."""
    run_dir = run_dir or Path("runs") / datetime.now().strftime("up-%Y%m%d-%H%M%S")
    u = Up(cfg, Path(run_dir), worlds)
    stop = u.interrupted
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    u.start()
    try:
        u.wait_ready(timeout_s)
    except BaseException:
        u.stop()
        raise
    echo(f"ready: router {cfg.zenoh.router_endpoint}, worlds {', '.join(world_ids(worlds))}; run folder "
         f"{u.run_dir} (logs, supervisord.conf); `daslam status`, `daslam down` or Ctrl-C")
    code = u.serve(stop)
    echo(f"stopped (supervisord exit code {code})")
    return code


# --- status / down -------------------------------------------------------------------------------------------
def status() -> dict:
    """``{"run_dir", "endpoint", "worlds", "processes": [{"name", "state", "pid", "description"}]}``."""
    rec = require_active()
    infos = _rpc(rec["socket"]).supervisor.getAllProcessInfo()
    procs = [{"name": i["name"], "state": i["statename"], "pid": i["pid"] or None, "description": i["description"]}
             for i in infos]
    return {"run_dir": rec["run_dir"], "endpoint": rec["endpoint"], "worlds": rec["worlds"], "processes": procs}


def down(timeout_s: float = 30.0) -> dict:
    """Ask the running ``up``'s supervisord to shut down and wait (with a deadline) until ``up`` has exited."""
    rec = require_active()
    try:
        _rpc(rec["socket"]).supervisor.shutdown()
    except (OSError, xmlrpc.client.Fault, xmlrpc.client.ProtocolError) as exc:
        raise SupervisorError(f"supervisord at {rec['socket']} did not accept the shutdown: {exc}") from None
    deadline = time.monotonic() + timeout_s
    pids = [rec.get("supervisord_pid"), rec.get("up_pid")]
    while any(_pid_alive(p) for p in pids if p):
        if time.monotonic() > deadline:
            raise SupervisorError(f"`daslam up` (pid {rec.get('up_pid')}) still running {timeout_s:.0f} s after the "
                                  f"shutdown; see {rec['run_dir']}")
        time.sleep(0.1)  # polling a pid: there is no event for another process's exit (bounded by the deadline)
    return rec


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie (exited, not yet reaped by its parent) counts as gone
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return True


# --- services for run / train / eval -------------------------------------------------------------------------
@contextlib.contextmanager
def worlds_for(cfg: DaslamConfig, n: int, connect: str | None = None, run_dir: Path | None = None,
               reuse_running: bool = True, echo=print) -> Iterator[tuple[str, list[str]]]:
    """Yield ``(router endpoint, world ids)`` of ``n`` ready worlds.

    ``connect``: use that router (its worlds w0..w{n-1} must be up). Otherwise a running ``daslam up`` with at least
    ``n`` worlds is used (unless not ``reuse_running``); with none, a router and ``n`` worlds are started
    (:class:`daslam.launch.Launch`, on a free port, logs in ``run_dir/services``) and stopped on exit.
    """
    from daslam.launch import Launch, free_endpoint

    worlds = world_ids(n)
    wanted = [keys.alive(w, s) for w in worlds for s in (keys.SIM, keys.SLAM)]
    endpoint = connect
    if endpoint is None and reuse_running:
        rec = find_active()
        if rec is not None and int(rec.get("worlds", 0)) >= n:
            endpoint = rec["endpoint"]
            echo(f"using the running `daslam up` at {endpoint} (run folder {rec['run_dir']})")
    if endpoint is not None:
        session = open_session(endpoint, lease_ms=cfg.zenoh.lease_ms)
        try:
            wait_alive(session, wanted, cfg.zenoh.wait_timeout_s)
        finally:
            session.close()
        yield endpoint, worlds
        return
    cfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"router_endpoint": free_endpoint()})})
    services_dir = Path(run_dir or Path("runs") / datetime.now().strftime("services-%Y%m%d-%H%M%S")) / "services"
    echo(f"starting a router and {n} world(s) at {cfg.zenoh.router_endpoint} (logs in {services_dir})")
    with Launch(cfg, services_dir) as launch:
        launch.router()
        for w in worlds:
            launch.service(keys.SIM, w)
            launch.service(keys.SLAM, w)
        launch.wait_ready(timeout_s=max(cfg.zenoh.wait_timeout_s, 15.0 + 10.0 * n))
        yield cfg.zenoh.router_endpoint, worlds
