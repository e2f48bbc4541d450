"""Client side of one world (sim + optional SLAM) in lock-step over Zenoh.

``send`` and ``gather`` are split so a vectorised env can send every world's command first and then collect, which
steps the worlds concurrently. Every wait has a deadline; a silent service raises :class:`ServiceUnavailable` naming
it and what it did not send.
"""

from __future__ import annotations

import queue
import threading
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
    """Drive one world. ``with_slam`` adds the SLAM to the lock-step (reset both, wait for its state each step).

    A step's messages (the sim's frame, with the truth inside, and the SLAM's state) are matched to the step in
    the Zenoh callbacks, which only decode and compare under a short lock; the main thread is woken once per step,
    when the step is complete, instead of once per message (each wake-up of a sleeping thread costs tens of
    microseconds here, a sizeable share of a lock-step step).
    """

    def __init__(self, session: zenoh.Session, world: str, with_slam: bool = True, timeout_s: float = 10.0):
        self.session, self.world, self.with_slam, self.timeout_s = session, world, with_slam, timeout_s
        self.episode = 0
        self.seq = 0
        self.rejected = 0
        self._q: queue.SimpleQueue[tuple[str, object]] = queue.SimpleQueue()  # ("step", outcome) | ("lost", name)
        self._lock = threading.Lock()
        self._want: tuple[int, int] | None = None  # (episode, seq) of the step in flight
        self._got: dict[str, msg.Message] = {}
        self._need = 2 if with_slam else 1
        self._declared = [session.declare_subscriber(keys.sim_frame(world), self._on("frame", msg.Frame))]
        if with_slam:
            self._declared.append(session.declare_subscriber(keys.slam_state(world), self._on("state", msg.SlamState)))
        self._cmd = session.declare_publisher(keys.sim_cmd(world), congestion_control=zenoh.CongestionControl.BLOCK,
                                              express=True)
        self._sim_reset = session.declare_querier(keys.sim_reset(world), timeout=timeout_s)
        self._slam_reset = session.declare_querier(keys.slam_reset(world), timeout=timeout_s) if with_slam else None
        self._declared += [self._cmd, self._sim_reset] + ([self._slam_reset] if with_slam else [])

    def _on(self, kind: str, cls: type[msg.Message]):
        def on_sample(sample: zenoh.Sample) -> None:  # zenoh thread: decode, match, enqueue; never block
            try:
                m = msg.decode(sample.payload.to_bytes(), cls)
            except msg.MessageDecodeError:
                with self._lock:
                    self.rejected += 1  # someone else's garbage on our keys: count it
                return
            with self._lock:
                if self._want is None or (m.episode, m.seq) != self._want:
                    return  # a late message of an abandoned step or episode
                self._got[kind] = m
                if len(self._got) < self._need:
                    return
                frame = self._got["frame"]
                out = StepOutcome(frame, frame.truth, self._got.get("state"))
                self._want, self._got = None, {}
            self._q.put(("step", out))

        return on_sample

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

    def reset(self, map_name: str, seed: int, start_index: int = 0, start_pose=None,
              random_start_clearance_m: float | None = None) -> ResetOutcome:
        self.episode += 1
        self.seq = 0
        with self._lock:
            self._want, self._got = None, {}
        self._drain()
        req = msg.SimReset(episode=self.episode, map=map_name, seed=seed, start_index=start_index,
                           start_pose=start_pose, random_start_clearance_m=random_start_clearance_m)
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
        with self._lock:  # armed before the put: the answer may arrive before put() returns
            self._want, self._got = (self.episode, self.seq), {}
        self._cmd.put(msg.encode(msg.Cmd(episode=self.episode, seq=self.seq, v_mps=float(v), w_radps=float(w))))

    def gather(self) -> StepOutcome:
        """Wait for the frame (with its truth) and the state of the last command sent."""
        deadline = time.monotonic() + self.timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                kind, item = self._q.get(timeout=left) if left > 0 else self._q.get_nowait()
            except queue.Empty:
                with self._lock:
                    missing = [k for k in ("frame", "state")[: self._need] if k not in self._got]
                who = {"frame": "sim", "state": "slam"}
                raise ServiceUnavailable(
                    f"world {self.world}: no {' or '.join(missing)} for episode {self.episode} seq {self.seq} "
                    f"within {self.timeout_s:.1f} s; is the {who[missing[0]]} service of world {self.world} alive?"
                ) from None
            if kind == "step":
                out: StepOutcome = item  # type: ignore[assignment]
                if out.frame.episode == self.episode and out.frame.seq == self.seq:
                    return out
                continue
            # a watched liveliness token vanished (see WatchedWorldClient)
            service = item
            if service == keys.SLAM and not self.with_slam:
                continue
            raise ServiceUnavailable(
                f"world {self.world}: the {service} service died during episode {self.episode} (step {self.seq}): "
                f"its liveliness token {keys.alive(self.world, service)} vanished; reset the env once it is back"
            )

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
