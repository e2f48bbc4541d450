"""Client side of one world (sim + optional SLAM) in lock-step over Zenoh.

``send`` and ``gather`` are split so a vectorised env can send every world's command first and then collect, which
steps the worlds concurrently. Every wait has a deadline; a silent service raises :class:`ServiceUnavailable` naming
it and what it did not send.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass

import zenoh

from daslam.shared import keys
from daslam.shared import messages as msg
from daslam.shared.transport import ServiceUnavailable, wait_alive, wait_queryable


@dataclass
class StepOutcome:
    frame: msg.Frame
    truth: msg.Truth
    state: msg.SlamState | None


@dataclass
class ResetOutcome:
    sim: msg.SimResetReply
    frame: msg.Frame
    state: msg.SlamState | None


class WorldClient:
    """Drive one world. ``with_slam`` adds the SLAM to the lock-step (reset both, wait for its state each step)."""

    def __init__(self, session: zenoh.Session, world: str, with_slam: bool = True, timeout_s: float = 10.0):
        self.session, self.world, self.with_slam, self.timeout_s = session, world, with_slam, timeout_s
        self.episode = 0
        self.seq = 0
        self.rejected = 0
        self._q: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        q = self._q
        self._declared = [
            session.declare_subscriber(keys.sim_frame(world), lambda s: q.put(("frame", s.payload.to_bytes()))),
            session.declare_subscriber(keys.sim_truth(world), lambda s: q.put(("truth", s.payload.to_bytes()))),
        ]
        if with_slam:
            self._declared.append(
                session.declare_subscriber(keys.slam_state(world), lambda s: q.put(("state", s.payload.to_bytes())))
            )
        self._cmd = session.declare_publisher(keys.sim_cmd(world), congestion_control=zenoh.CongestionControl.BLOCK,
                                              express=True)
        self._sim_reset = session.declare_querier(keys.sim_reset(world), timeout=timeout_s)
        self._slam_reset = session.declare_querier(keys.slam_reset(world), timeout=timeout_s) if with_slam else None
        self._declared += [self._cmd, self._sim_reset] + ([self._slam_reset] if with_slam else [])

    def wait_ready(self, timeout_s: float | None = None) -> None:
        services = [keys.SIM] + ([keys.SLAM] if self.with_slam else [])
        wait_alive(self.session, [keys.alive(self.world, s) for s in services], timeout_s or self.timeout_s)

    # --- reset -----------------------------------------------------------------------------------------------
    def _query(self, querier: zenoh.Querier, what: str, payload: bytes) -> bytes:
        wait_queryable(querier, what, self.timeout_s)
        for reply in querier.get(payload=payload):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise ServiceUnavailable(f"{what} of world {self.world} answered with an error: {reply.err.payload}")
        raise ServiceUnavailable(f"{what} of world {self.world} did not answer within {self.timeout_s:.1f} s")

    def reset(self, map_name: str, seed: int, start_index: int = 0, start_pose=None) -> ResetOutcome:
        self.episode += 1
        self.seq = 0
        self._drain()
        req = msg.SimReset(episode=self.episode, map=map_name, seed=seed, start_index=start_index,
                           start_pose=start_pose)
        reply = msg.decode(self._query(self._sim_reset, "sim reset", msg.encode(req)), msg.SimResetReply)
        if not reply.ok:
            raise ValueError(f"sim of world {self.world} refused the reset: {reply.error}")
        frame = msg.decode(reply.frame, msg.Frame)
        state = None
        if self._slam_reset is not None:
            sreq = msg.SlamReset(episode=self.episode, start_pose=reply.start_pose, grid=reply.grid,
                                 observable=reply.observable, frame=reply.frame)
            sreply = msg.decode(self._query(self._slam_reset, "slam reset", msg.encode(sreq)), msg.SlamResetReply)
            if not sreply.ok:
                raise ValueError(f"slam of world {self.world} refused the reset: {sreply.error}")
            state = msg.decode(sreply.state, msg.SlamState)
        return ResetOutcome(reply, frame, state)

    # --- step ------------------------------------------------------------------------------------------------
    def send(self, v: float, w: float) -> None:
        self.seq += 1
        self._cmd.put(msg.encode(msg.Cmd(episode=self.episode, seq=self.seq, v_mps=float(v), w_radps=float(w))))

    def gather(self) -> StepOutcome:
        """Wait for the frame, truth (and state) of the last command sent."""
        want = {"frame": None, "truth": None, **({"state": None} if self.with_slam else {})}
        kinds = {"frame": msg.Frame, "truth": msg.Truth, "state": msg.SlamState}
        deadline = time.monotonic() + self.timeout_s
        while any(v is None for v in want.values()):
            left = deadline - time.monotonic()
            try:
                kind, data = self._q.get(timeout=max(left, 0.0)) if left > 0 else self._q.get_nowait()
            except queue.Empty:
                missing = [k for k, v in want.items() if v is None]
                who = {"frame": "sim", "truth": "sim", "state": "slam"}
                raise ServiceUnavailable(
                    f"world {self.world}: no {' or '.join(missing)} for episode {self.episode} seq {self.seq} "
                    f"within {self.timeout_s:.1f} s; is the {who[missing[0]]} service of world {self.world} alive?"
                ) from None
            if kind == "lost":  # a watched liveliness token vanished (see WatchedWorldClient)
                service = data.decode()
                if service == keys.SLAM and not self.with_slam:
                    continue
                raise ServiceUnavailable(
                    f"world {self.world}: the {service} service died during episode {self.episode} (step {self.seq}): "
                    f"its liveliness token {keys.alive(self.world, service)} vanished; reset the env once it is back"
                )
            try:
                m = msg.decode(data, kinds[kind])
            except msg.MessageDecodeError:
                self.rejected += 1  # someone else's garbage on our keys: count it, keep waiting
                continue
            if m.episode == self.episode and m.seq == self.seq:
                want[kind] = m
        return StepOutcome(want["frame"], want["truth"], want.get("state"))

    def step(self, v: float, w: float) -> StepOutcome:
        self.send(v, w)
        return self.gather()

    def _drain(self) -> None:
        while True:
            try:
                self._q.get_nowait()
            except queue.Empty:
                return

    def close(self) -> None:
        for d in reversed(self._declared):
            d.undeclare()
        self._declared.clear()
