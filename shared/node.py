"""A small dora-style node runtime: declared inputs feed one queue; the service's ``main()`` loops over events.

Zenoh callbacks only enqueue (never block, never call Zenoh); the main thread decodes, handles, publishes and replies.
SIGINT and SIGTERM end the loop; :meth:`Node.close` undeclares everything and closes the session from the main thread,
so a service always exits within a bound.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import zenoh

from . import keys
from .transport import open_session

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Event:
    """One input event: ``payload`` is the raw bytes of a sample, or the :class:`zenoh.Query` of a queryable."""

    input: str
    payload: Any


class Node:
    """One service's connection: inputs (subscribers, queryables), outputs (publishers), a liveliness token."""

    def __init__(self, endpoint: str, world: str, service: str, lease_ms: int = 2000):
        self.world, self.service = world, service
        self.session = open_session(endpoint, "client", lease_ms)
        self.events_q: queue.SimpleQueue[Event | None] = queue.SimpleQueue()
        self.counters: Counter[str] = Counter()
        self._declared: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._stop = threading.Event()
        self._token: zenoh.LivelinessToken | None = None

    # --- declarations ----------------------------------------------------------------------------------------
    def subscribe(self, name: str, key: str) -> None:
        q = self.events_q

        def on_sample(sample: zenoh.Sample) -> None:
            q.put(Event(name, sample.payload.to_bytes()))

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def serve(self, name: str, key: str) -> None:
        """Declare a queryable; each query arrives as an event and must be answered with :meth:`reply`."""
        q = self.events_q
        self._declared.append(self.session.declare_queryable(key, lambda query: q.put(Event(name, query))))

    def publisher(self, name: str, key: str, *, drop: bool = False) -> zenoh.Publisher:
        cc = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
        pub = self.session.declare_publisher(key, congestion_control=cc, express=not drop)
        self._publishers[name] = pub
        self._declared.append(pub)
        return pub

    def announce(self) -> None:
        """Declare this service's liveliness token: do it once every input and output is declared."""
        self._token = self.session.liveliness().declare_token(keys.alive(self.world, self.service))

    # --- runtime ---------------------------------------------------------------------------------------------
    def put(self, name: str, payload: bytes) -> None:
        self._publishers[name].put(payload)

    @staticmethod
    def reply(query: zenoh.Query, payload: bytes) -> None:
        query.reply(query.key_expr, payload)
        query.drop()

    @property
    def running(self) -> bool:
        return not self._stop.is_set()

    def next_event(self, timeout_s: float | None = None) -> Event | None:
        """The next event, or None when ``timeout_s`` passes without one or the node was stopped."""
        if self._stop.is_set():
            return None
        try:
            ev = self.events_q.get(timeout=timeout_s)
        except queue.Empty:
            return None
        return ev

    def events(self, timeout_s: float | None = None) -> Iterator[Event | None]:
        """Yield events until stopped; yields ``None`` when ``timeout_s`` passes with no event (for periodic work)."""
        while self.running:
            ev = self.next_event(timeout_s)
            if ev is not None or self.running:
                yield ev

    def stop(self) -> None:
        self._stop.set()
        self.events_q.put(None)

    def install_signal_handlers(self) -> None:
        def handler(signum, _frame):
            log.info("%s/%s: signal %d, stopping", self.world, self.service, signum)
            self.stop()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._declared.clear()
        self.session.close()

    def __enter__(self) -> "Node":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
