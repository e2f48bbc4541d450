"""SLAM service: one world's pose graph and occupancy grid, fed by the simulator's frames over Zenoh.

Inputs:  ``sim/frame`` (Frame), ``slam/reset`` (queryable: SlamReset -> SlamResetReply),
         ``slam/grid_now`` (queryable: the current Grid)
Outputs: ``slam/state`` (SlamState per frame, reliable), ``slam/grid`` (Grid, rate-limited, may drop),
         liveliness ``alive/slam``

The SLAM never reads the ground truth. Frames of another episode than the last reset are ignored and counted.
"""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np

from daslam.shared import keys
from daslam.shared import messages as msg
from daslam.shared.config import DaslamConfig
from daslam.shared.node import Node

from .core import Slam

log = logging.getLogger("daslam.slam")


class SlamService:
    """Service logic without transport: each handler returns what to send."""

    def __init__(self, cfg: DaslamConfig):
        self.cfg = cfg
        self.slam = Slam(cfg.slam)
        self.episode = -1
        self.rejected: Counter[str] = Counter()
        self.frames_since_grid = 0

    def handle_reset(self, req: msg.SlamReset) -> msg.SlamResetReply:
        try:
            observable = msg.unpack_mask(req.observable, req.grid) if req.observable else None
            first = msg.decode(req.frame, msg.Frame) if req.frame else None
        except msg.MessageDecodeError as exc:
            return msg.SlamResetReply(episode=req.episode, ok=False, error=str(exc))
        self.slam.reset(tuple(req.start_pose), req.grid, observable)
        self.episode = req.episode
        self.frames_since_grid = 0
        state = b""
        if first is not None:
            state = msg.encode(self._state(first, self._process(first)))
        return msg.SlamResetReply(episode=req.episode, ok=True, state=state)

    def _process(self, frame: msg.Frame):
        return self.slam.process(frame.ranges_array(), frame.geometry, frame.odom, frame.sim_time_s)

    def handle_frame(self, frame: msg.Frame) -> tuple[msg.SlamState | None, msg.Grid | None]:
        if frame.episode != self.episode:
            self.rejected["other_episode"] += 1
            return None, None
        est = self._process(frame)
        state = self._state(frame, est)
        self.frames_since_grid += 1
        grid = None
        if self.frames_since_grid >= self.cfg.slam.grid_publish_every_frames:
            self.frames_since_grid = 0
            grid = self.grid(frame.seq)
        return state, grid

    def grid(self, seq: int) -> msg.Grid:
        cells = np.ascontiguousarray(self.slam.grid_cells(), dtype=np.int8)
        return msg.Grid(episode=self.episode, seq=seq, info=self.slam.grid_info(), cells=cells.tobytes())

    def _state(self, frame: msg.Frame, est) -> msg.SlamState:
        c_obs, c_lit = self.slam.completeness()
        x, y, th = est.pose
        return msg.SlamState(
            episode=frame.episode, seq=frame.seq, sim_time_s=frame.sim_time_s, x_m=x, y_m=y, theta_rad=th,
            cov=tuple(float(v) for v in np.asarray(est.cov).ravel()), d_opt=float(est.d_opt),
            entropy=float(est.entropy), completeness=float(c_obs), completeness_literal=float(c_lit),
            keyframes=int(est.keyframes), loop_closures=int(est.loop_closures),
            rejected_frames=int(sum(self.rejected.values()) + est.rejected), status=est.status)


def main(cfg: DaslamConfig) -> None:
    world = cfg.world
    service = SlamService(cfg)
    with Node(cfg.zenoh.router_endpoint, world, keys.SLAM, cfg.zenoh.lease_ms) as node:
        node.install_signal_handlers()
        node.subscribe("frame", keys.sim_frame(world))
        node.serve("reset", keys.slam_reset(world))
        node.serve("grid_now", keys.slam_grid_query(world))
        node.publisher("state", keys.slam_state(world))
        node.publisher("grid", keys.slam_grid(world), drop=True)
        node.announce()
        log.info("slam of world %s up on %s", world, cfg.zenoh.router_endpoint)
        for ev in node.events(timeout_s=0.5):
            if ev is None:
                continue
            if ev.input == "frame":
                try:
                    frame = msg.decode(ev.payload, msg.Frame)
                except msg.MessageDecodeError as exc:
                    service.rejected["malformed"] += 1
                    log.warning("rejected frame: %s", exc)
                    continue
                state, grid = service.handle_frame(frame)
                if state is not None:
                    node.put("state", msg.encode(state))
                if grid is not None:
                    node.put("grid", msg.encode(grid))
            elif ev.input == "reset":
                try:
                    reply = service.handle_reset(msg.decode(ev.payload.payload.to_bytes(), msg.SlamReset))
                except msg.MessageDecodeError as exc:
                    reply = msg.SlamResetReply(episode=-1, ok=False, error=str(exc))
                node.reply(ev.payload, msg.encode(reply))
            elif ev.input == "grid_now":
                node.reply(ev.payload, msg.encode(service.grid(-1)))
        log.info("slam of world %s stopping; rejected frames: %s", world, dict(service.rejected))
