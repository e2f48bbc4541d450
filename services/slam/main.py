"""SLAM service: one world's pose graph and occupancy grid, fed by the simulator's frames over Zenoh.

Inputs:  ``sim/frame`` (Frame), ``slam/reset`` (queryable: SlamReset -> SlamResetReply),
         ``slam/grid_now`` (queryable: the current Grid)
Outputs: ``slam/state`` (SlamState per frame, reliable), ``slam/grid`` (Grid, rate-limited, may drop),
         liveliness ``alive/slam``

The SLAM never reads the ground truth. Frames of another episode than the last reset are ignored and counted.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter

import numpy as np

from daslam.shared import entities as ent
from daslam.shared import keys
from daslam.shared import messages as msg
from daslam.shared.config import DaslamConfig
from daslam.shared.node import Node
from daslam.shared.recording import open_recorder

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


class SlamRecording:
    """Logs the SLAM's output after each frame: estimated pose, metrics, and rate-limited grid, trajectory and pose
    graph (at once after a loop closure). ``SlamService`` itself knows nothing of it."""

    def __init__(self, rec, service: SlamService):
        self.rec, self.service = rec, service
        self.loops = -1

    def __call__(self, state: msg.SlamState, grid: msg.Grid | None = None) -> None:
        rec, slam = self.rec, self.service.slam
        rec.set_time(state.sim_time_s, state.seq, state.episode)
        rec.pose(ent.ESTIMATE, state.x_m, state.y_m, state.theta_rad, trail=False)
        rec.scalar(ent.COMPLETENESS, state.completeness)
        rec.scalar(ent.ENTROPY, state.entropy)
        rec.scalar(ent.D_OPT, state.d_opt)
        if rec.due("grid"):
            if grid is not None:
                rec.grid(grid.cells_array(), grid.info)
            else:
                rec.grid(slam.grid_cells(), slam.grid_info())
        loop_closed = state.loop_closures != self.loops
        if rec.due("trajectory") or loop_closed:
            kf = slam.trajectory()
            rec.trajectory(ent.ESTIMATE, np.vstack([kf[:, :2], [[state.x_m, state.y_m]]]))
        if rec.due("graph") or loop_closed:
            rec.graph(slam.trajectory()[:, :2], slam.graph_edges())
            rec.scalar(ent.KEYFRAMES, state.keyframes)
            rec.scalar(ent.LOOP_CLOSURES, state.loop_closures)
            if loop_closed and self.loops >= 0 and state.loop_closures > self.loops:
                rec.event(f"loop closure ({state.loop_closures} so far, {state.keyframes} keyframes)")
        self.loops = state.loop_closures


def _box_room_ranges(pose: tuple[float, float, float], geometry: msg.ScanGeometry, half_m: float) -> np.ndarray:
    """Ranges from ``pose`` to the walls of the square room [-half_m, half_m]^2 (for the warm-up)."""
    a = geometry.angles() + pose[2]
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (half_m - pose[0]) / c, np.where(c < 0, (-half_m - pose[0]) / c, np.inf))
        ty = np.where(s > 0, (half_m - pose[1]) / s, np.where(s < 0, (-half_m - pose[1]) / s, np.inf))
    return np.minimum(tx, ty).astype(np.float32)


def warm_up(slam: Slam, geometry: msg.ScanGeometry, keyframes: int = 12) -> float:
    """Drive the SLAM through a few keyframes in a synthetic room so numba compiles (or loads from its cache) the
    grid and matcher kernels before the service declares itself alive: the first real frame must meet the client's
    step deadline (a cold compile of two services at once took more than its 10 s here). Returns seconds taken."""
    t0 = time.perf_counter()
    step_m = max(slam.cfg.keyframe_distance_m * 1.25, 0.05)
    for k in range(keyframes):
        pose = (-1.0 + step_m * k, 0.2 * math.sin(k), 0.1 * k)
        if k == 0:
            slam.reset(pose)
        slam.process(_box_room_ranges(pose, geometry, 2.5), geometry, pose, 0.1 * k)
    slam.reset((0.0, 0.0, 0.0))
    return time.perf_counter() - t0


def main(cfg: DaslamConfig) -> None:
    world = cfg.world
    service = SlamService(cfg)
    lid = cfg.sim.lidar
    took = warm_up(service.slam, msg.ScanGeometry(0.0, 2 * math.pi / lid.beams, lid.range_min_m, lid.range_max_m,
                                                  lid.beams))
    log.info("slam of world %s warmed up in %.1f s", world, took)
    # the recorder is closed (flushed) last, after the node, also when the loop ends by SIGINT/SIGTERM
    with open_recorder(cfg, keys.SLAM) as rec, Node(cfg.zenoh.router_endpoint, world, keys.SLAM,
                                                    cfg.zenoh.lease_ms) as node:
        record = SlamRecording(rec, service)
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
                if rec.enabled and state is not None:
                    record(state, grid)
            elif ev.input == "reset":
                try:
                    reply = service.handle_reset(msg.decode(ev.payload.payload.to_bytes(), msg.SlamReset))
                except msg.MessageDecodeError as exc:
                    reply = msg.SlamResetReply(episode=-1, ok=False, error=str(exc))
                node.reply(ev.payload, msg.encode(reply))
                if rec.enabled and reply.ok and reply.state:
                    record.loops = -1
                    record(msg.decode(reply.state, msg.SlamState))
            elif ev.input == "grid_now":
                node.reply(ev.payload, msg.encode(service.grid(-1)))
        log.info("slam of world %s stopping; rejected frames: %s", world, dict(service.rejected))
