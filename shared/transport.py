"""Zenoh sessions: the router, client sessions, and readiness by liveliness tokens.

Rules measured here (see docs/design.md): clients connect to one router by explicit endpoint with multicast
scouting off; sessions open only after any fork; callbacks never block nor call Zenoh; sessions are undeclared and
closed from the main thread before exit.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterable

import zenoh

from . import keys


class ServiceUnavailable(TimeoutError):
    """A service did not announce itself (or did not answer) within its deadline; the text names it."""


def make_config(endpoint: str, mode: str = "client", lease_ms: int = 2000) -> zenoh.Config:
    """A Zenoh config: ``client`` connects to ``endpoint``; ``router`` listens on it. No multicast scouting."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false" if mode == "client" else "true")
    conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    if mode == "router":
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    else:
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        # Fail fast with a clear error instead of retrying forever when no router listens.
        conf.insert_json5("connect/timeout_ms", "3000")
    return conf


def open_session(endpoint: str, mode: str = "client", lease_ms: int = 2000) -> zenoh.Session:
    """Open a session; raises :class:`ServiceUnavailable` naming the endpoint when no router answers."""
    try:
        return zenoh.open(make_config(endpoint, mode, lease_ms))
    except zenoh.ZError as exc:
        what = "listen on" if mode == "router" else "reach the Zenoh router at"
        raise ServiceUnavailable(f"could not {what} {endpoint}: {exc}") from None


def alive_services(session: zenoh.Session, pattern: str = keys.alive_any(), timeout_s: float = 1.0) -> set[str]:
    """Key expressions of the liveliness tokens currently alive under ``pattern``."""
    found = set()
    for reply in session.liveliness().get(pattern, timeout=timeout_s):
        if reply.ok is not None:
            found.add(str(reply.ok.key_expr))
    return found


def wait_alive(session: zenoh.Session, tokens: Iterable[str], timeout_s: float) -> None:
    """Block until every liveliness token in ``tokens`` is alive; :class:`ServiceUnavailable` after ``timeout_s``."""
    wanted = set(tokens)
    present: set[str] = set()
    changed = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:  # zenoh thread: only set state
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            present.add(key)
        else:
            present.discard(key)
        changed.set()

    deadline = time.monotonic() + timeout_s
    subs = [session.liveliness().declare_subscriber(t, on_sample, history=True) for t in wanted]
    try:
        while not wanted <= present:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = ", ".join(sorted(wanted - present))
                raise ServiceUnavailable(f"no liveliness token after {timeout_s:.1f} s for: {missing}")
            changed.wait(min(left, 0.5))
            changed.clear()
    finally:
        for s in subs:
            s.undeclare()


def wait_queryable(querier: zenoh.Querier, what: str, timeout_s: float) -> None:
    """Block until ``querier`` matches a queryable (a get before discovery returns nothing at once)."""
    if querier.matching_status.matching:
        return
    matched = threading.Event()
    listener = querier.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        if not (querier.matching_status.matching or matched.wait(timeout_s)):
            raise ServiceUnavailable(f"{what}: no queryable on {querier.key_expr} after {timeout_s:.1f} s")
    finally:
        listener.undeclare()
