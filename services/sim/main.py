"""Simulator service: one world's pybullet scene, driven by velocity commands over Zenoh.

Inputs:  ``sim/cmd`` (Cmd), ``sim/reset`` (queryable: SimReset -> SimResetReply)
Outputs: ``sim/frame`` (Frame with its Truth inside, reliable), liveliness ``alive/sim``

Lock-step mode advances one control period per command and the frame carries the command's (episode, seq).
Free-running mode advances at ``real_time_factor`` holding the newest command; frames count their own seq.
A command that is malformed, out of range or of a stale episode is rejected and counted; the service stays up.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter

import numpy as np

from daslam.maps import MapError, OccupancyMap, load_map
from daslam.shared import entities as ent
from daslam.shared import keys
from daslam.shared import messages as msg
from daslam.shared.config import DaslamConfig
from daslam.shared.node import Node
from daslam.shared.recording import open_recorder, scan_points

from .world import World

log = logging.getLogger("daslam.sim")


class Simulator:
    """Service logic without transport: ``handle_cmd`` / ``handle_reset`` return the messages to send."""

    def __init__(self, cfg: DaslamConfig):
        self.cfg = cfg
        self.world = World(cfg.sim)
        self.rejected: Counter[str] = Counter()
        self.episode = -1
        self.seq = 0
        self.rng = np.random.default_rng(0)
        self.map: OccupancyMap | None = None
        self._observable_cache: dict[tuple, bytes] = {}
        lid = cfg.sim.lidar
        self.geometry = msg.ScanGeometry(0.0, 2 * math.pi / lid.beams, lid.range_min_m, lid.range_max_m, lid.beams)

    def warm_up(self) -> float:
        """Step and scan once in a small walled room so numba compiles (or loads from its cache) the ray caster
        before the service declares itself alive: the first reset must meet the client's deadline. The room is
        replaced by the first reset's map. Returns the seconds taken."""
        t0 = time.perf_counter()
        solid = np.zeros((40, 40), dtype=bool)
        solid[[0, -1], :] = solid[:, [0, -1]] = True
        self.world.load(solid, 0.05, (0.0, 0.0))
        self.world.reset((1.0, 1.0, 0.0), self.rng)
        self.world.step(0.1, 0.1, self.rng)
        self.world.scan(self.rng)
        self.map = None
        return time.perf_counter() - t0

    # --- reset -----------------------------------------------------------------------------------------------
    def handle_reset(self, req: msg.SimReset) -> msg.SimResetReply:
        try:
            m = load_map(req.map)
        except MapError as exc:
            return msg.SimResetReply(episode=req.episode, ok=False, error=str(exc))
        if self.map is None or self.map.source != m.source:
            self.world.load(m.solid, m.resolution_m, (m.origin_x_m, m.origin_y_m))
            self.map = m
        if req.start_pose is not None:
            start = tuple(float(v) for v in req.start_pose)
        elif req.random_start_clearance_m is not None:
            try:  # its own stream of the episode seed: the sim's noise stream stays as with a listed start
                start = m.random_free_pose(np.random.default_rng([req.seed, 1]), req.random_start_clearance_m)
            except MapError as exc:
                return msg.SimResetReply(episode=req.episode, ok=False, error=str(exc))
        else:
            start = m.start_poses[req.start_index % len(m.start_poses)]
        if self.world.inside_solid(start) or self.world.clearance(start) < self.cfg.sim.collision_distance_m:
            return msg.SimResetReply(episode=req.episode, ok=False,
                                     error=f"start pose {start} of map {m.name} is inside or too near a wall")
        self.rng = np.random.default_rng(req.seed)
        self.episode, self.seq = req.episode, 0
        self.world.reset(start, self.rng)
        # The observable cells depend only on the start's free component (random starts would grow a per-pose cache).
        row, col = m.cell_of(start[0], start[1])
        key = (str(m.source), int(m.free_component_labels[row, col]))
        if key not in self._observable_cache:
            self._observable_cache[key] = msg.pack_mask(m.observable_mask(start))
        frame, _ = self._observe(0.0, 0.0, collided=False, clearance=self.world.clearance(start))
        return msg.SimResetReply(episode=req.episode, ok=True, start_pose=start, grid=m.grid_info(),
                                 observable=self._observable_cache[key], geometry=self.geometry,
                                 frame=msg.encode(frame))

    # --- commands --------------------------------------------------------------------------------------------
    def check_cmd(self, cmd: msg.Cmd, lockstep: bool = True) -> str | None:
        """Why ``cmd`` must be rejected, or None (free-running mode ignores seq)."""
        robot = self.cfg.sim.robot
        if cmd.episode != self.episode:
            return "stale_episode"
        if lockstep and cmd.seq != self.seq + 1:
            return "out_of_order"
        if not (math.isfinite(cmd.v_mps) and math.isfinite(cmd.w_radps)):
            return "not_finite"
        if abs(cmd.v_mps) > robot.max_v_mps + 1e-9 or abs(cmd.w_radps) > robot.max_w_radps + 1e-9:
            return "out_of_range"
        return None

    def step(self, v: float, w: float, seq: int) -> tuple[msg.Frame, msg.Truth]:
        """Advance one control period; the frame carries the truth too (``frame.truth is truth``)."""
        result = self.world.step(v, w, self.rng)
        self.seq = seq
        return self._observe(v, w, result.collided, result.clearance_m)

    def _observe(self, v, w, collided, clearance) -> tuple[msg.Frame, msg.Truth]:
        ranges = self.world.scan(self.rng)
        ox, oy, oth = (float(v) for v in self.world.odometry.pose)
        t = float(self.world.time_s)
        x, y, th = (float(v) for v in self.world.pose)
        truth = msg.Truth(episode=self.episode, seq=self.seq, sim_time_s=t, x_m=x, y_m=y, theta_rad=th,
                          clearance_m=float(clearance))
        frame = msg.Frame(episode=self.episode, seq=self.seq, sim_time_s=t, odom_x_m=ox, odom_y_m=oy,
                          odom_theta_rad=oth, v_mps=v, w_radps=w, collided=collided, geometry=self.geometry,
                          ranges=ranges.tobytes(), truth=truth)
        return frame, truth

    def close(self) -> None:
        self.world.close()


def record_frame(rec, frame: msg.Frame, x: float, y: float, theta: float) -> None:
    """Log one frame (true pose, scan in the map frame from the true pose, command, collision) to ``rec``."""
    rec.set_time(frame.sim_time_s, frame.seq, frame.episode)
    rec.pose(ent.TRUTH, x, y, theta)
    if rec.due("scan"):
        rec.scan(scan_points(x, y, theta, frame.ranges_array(), frame.geometry))
    rec.action(frame.v_mps, frame.w_radps)
    if frame.collided:
        rec.event(f"collision at seq {frame.seq} (episode {frame.episode})", "WARN")


def main(cfg: DaslamConfig) -> None:
    world = cfg.world
    sim = Simulator(cfg)
    log.info("sim of world %s warmed up in %.2f s", world, sim.warm_up())
    free = cfg.sim.mode == "free"
    tick_s = cfg.sim.control_period_s / cfg.sim.real_time_factor
    latest = (0.0, 0.0)
    # the recorder is closed (flushed) last, after the node, also when the loop ends by SIGINT/SIGTERM
    with open_recorder(cfg, keys.SIM) as rec, Node(cfg.zenoh.router_endpoint, world, keys.SIM,
                                                   cfg.zenoh.lease_ms) as node:
        node.install_signal_handlers()
        node.subscribe("cmd", keys.sim_cmd(world))
        node.serve("reset", keys.sim_reset(world))
        node.publisher("frame", keys.sim_frame(world))
        node.announce()
        log.info("sim of world %s up (%s mode) on %s", world, cfg.sim.mode, cfg.zenoh.router_endpoint)

        def publish(frame: msg.Frame, truth: msg.Truth) -> None:
            node.put("frame", msg.encode(frame))  # the truth rides inside: one put per step
            if rec.enabled:
                record_frame(rec, frame, truth.x_m, truth.y_m, truth.theta_rad)

        next_tick = time.monotonic() + tick_s
        while node.running:
            ev = node.next_event(max(0.0, next_tick - time.monotonic()) if free and sim.episode >= 0 else 0.5)
            if ev is not None and ev.input == "reset":
                try:
                    reply = sim.handle_reset(msg.decode(ev.payload.payload.to_bytes(), msg.SimReset))
                except msg.MessageDecodeError as exc:
                    sim.rejected["bad_reset"] += 1
                    reply = msg.SimResetReply(episode=-1, ok=False, error=str(exc))
                node.reply(ev.payload, msg.encode(reply))
                latest, next_tick = (0.0, 0.0), time.monotonic() + tick_s
                if rec.enabled and reply.ok:
                    record_frame(rec, msg.decode(reply.frame, msg.Frame), *reply.start_pose)
                    rec.event(f"reset: episode {reply.episode} at {tuple(round(v, 2) for v in reply.start_pose)}")
            elif ev is not None and ev.input == "cmd":
                try:
                    cmd = msg.decode(ev.payload, msg.Cmd)
                    why = sim.check_cmd(cmd, lockstep=not free)
                except msg.MessageDecodeError as exc:
                    cmd, why = None, "malformed"
                    log.warning("rejected command: %s", exc)
                if why is not None:
                    sim.rejected[why] += 1
                elif free:
                    latest = (cmd.v_mps, cmd.w_radps)
                else:
                    publish(*sim.step(cmd.v_mps, cmd.w_radps, cmd.seq))
            if free and sim.episode >= 0 and time.monotonic() >= next_tick:
                publish(*sim.step(latest[0], latest[1], sim.seq + 1))
                next_tick += tick_s
        log.info("sim of world %s stopping; rejected commands: %s", world, dict(sim.rejected))
    sim.close()
