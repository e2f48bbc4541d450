"""The Zenoh router of a deployment: a router-mode session listening on one explicit endpoint."""

from __future__ import annotations

import logging
import signal
import threading

from . import keys
from .transport import open_session

log = logging.getLogger("daslam.router")


def main(endpoint: str, lease_ms: int = 2000) -> None:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_session(endpoint, "router", lease_ms) as session:
        token = session.liveliness().declare_token(keys.alive("_", keys.ROUTER))
        log.info("router listening on %s", endpoint)
        while not stop.wait(0.5):
            pass
        token.undeclare()
    log.info("router on %s stopped", endpoint)
