"""The main job (for now): start a router and a world, drive the robot with a wall-avoiding reflex, report."""

from __future__ import annotations

import math
import time
from datetime import datetime
from pathlib import Path

import numpy as np

from daslam.launch import Launch, free_endpoint
from daslam.maps import load_map
from daslam.plots import plot_run
from daslam.shared.config import DaslamConfig
from daslam.shared.transport import open_session

from .world_client import WorldClient

FORWARD, LEFT, RIGHT = (0.5, 0.0), (0.05, 0.3), (0.05, -0.3)  # the paper's actions (m/s, rad/s)


def reflex(ranges: np.ndarray, range_max: float) -> tuple[float, float]:
    """Forward unless something is close ahead; then turn toward the more open side."""
    r = np.where(np.isfinite(ranges), ranges, range_max)
    n = len(r)
    front = min(r[: n // 12].min(), r[-n // 12 :].min())
    if front > 0.45:
        return FORWARD
    left, right = r[n // 12 : n // 4].mean(), r[-n // 4 : -n // 12].mean()
    return LEFT if left >= right else RIGHT


def drive_demo(cfg: DaslamConfig, map_name: str, seconds: float, seed: int, out: Path | None) -> dict:
    run_dir = out or Path("runs") / datetime.now().strftime("run-%Y%m%d-%H%M%S")
    if cfg.zenoh.router_endpoint == type(cfg).model_fields["zenoh"].default.router_endpoint:
        cfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"router_endpoint": free_endpoint()})})
    t0 = time.perf_counter()
    with Launch(cfg, run_dir) as launch:
        launch.router()
        launch.service("sim")
        launch.wait_ready()
        with open_session(cfg.zenoh.router_endpoint) as session:
            client = WorldClient(session, cfg.world, with_slam=False, timeout_s=cfg.agent.step_timeout_s)
            try:
                client.wait_ready()
                reset = client.reset(map_name, seed)
                frame = reset.frame
                steps = int(round(seconds / cfg.sim.control_period_s))
                path = 0.0
                prev = reset.sim.start_pose
                truth_xy, odom_xy = [prev[:2]], [prev[:2]]
                min_range = math.inf
                collided = False
                t_steps = time.perf_counter()
                for _ in range(steps):
                    v, w = reflex(frame.ranges_array(), frame.geometry.range_max_m)
                    out_ = client.step(v, w)
                    frame, truth = out_.frame, out_.truth
                    path += math.hypot(truth.x_m - prev[0], truth.y_m - prev[1])
                    prev = (truth.x_m, truth.y_m)
                    truth_xy.append(prev)
                    odom_xy.append(frame.odom[:2])
                    r = frame.ranges_array()
                    min_range = min(min_range, float(r[np.isfinite(r)].min(initial=math.inf)))
                    if frame.collided:
                        collided = True
                        break
                wall_steps = time.perf_counter() - t_steps
                odo_err = math.hypot(frame.odom_x_m - truth.x_m, frame.odom_y_m - truth.y_m)
            finally:
                client.close()
    png = _picture(run_dir / "run.png", map_name, np.array(truth_xy), np.array(odom_xy), frame, truth)
    return {
        "map": map_name,
        "steps": client.seq,
        "sim_time_s": frame.sim_time_s,
        "path_length_m": path,
        "final_pose": f"({truth.x_m:.2f}, {truth.y_m:.2f}, {math.degrees(truth.theta_rad):.0f} deg)",
        "odometry_error_m": odo_err,
        "closest_obstacle_m": min_range,
        "beams_per_scan": frame.geometry.beams,
        "collided": collided,
        "steps_per_s": client.seq / wall_steps if wall_steps > 0 else 0.0,
        "wall_time_s": time.perf_counter() - t0,
        "run_dir": str(run_dir),
        "picture": str(png),
    }


def _picture(path: Path, map_name: str, truth_xy, odom_xy, frame, truth) -> Path:
    m = load_map(map_name)
    r = frame.ranges_array()
    a = frame.geometry.angles() + truth.theta_rad
    ok = np.isfinite(r)
    scan = np.stack([truth.x_m + r[ok] * np.cos(a[ok]), truth.y_m + r[ok] * np.sin(a[ok])], axis=1)
    x0, y0 = m.origin_x_m, m.origin_y_m
    extent = (x0, x0 + m.width * m.resolution_m, y0, y0 + m.height * m.resolution_m)
    background = np.where(m.solid, 0.0, 1.0)
    return plot_run(path, f"{m.name}: {len(truth_xy) - 1} steps", background, extent,
                    {"ground truth": truth_xy, "wheel odometry": odom_xy}, scan, (truth.x_m, truth.y_m, truth.theta_rad))
