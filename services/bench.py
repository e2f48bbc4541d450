"""``daslam bench``: measurements of the pipeline's parts (a benchmark, not a test).

Each measurement is a function returning a dict of figures; the CLI runs them and prints one table (and JSON).
"""

from __future__ import annotations

import statistics
import time
import timeit

import numpy as np

from daslam.shared import messages as msg
from daslam.shared.config import DaslamConfig

ACTIONS = [(0.5, 0.0), (0.05, 0.3), (0.05, -0.3)]


def codec() -> dict:
    """Encode/decode cost of a 360-beam frame and a 200x200 grid (microseconds, best of 5 x 20k)."""
    geo = msg.ScanGeometry(0.0, np.pi / 180, 0.12, 3.5, 360)
    frame = msg.Frame(episode=1, seq=1, sim_time_s=0.1, odom_x_m=0.0, odom_y_m=0.0, odom_theta_rad=0.0, v_mps=0.5,
                      w_radps=0.0, collided=False, geometry=geo, ranges=msg.f32_bytes(np.ones(360)))
    grid = msg.Grid(episode=1, seq=1, info=msg.GridInfo(200, 200, 0.05, 0.0, 0.0), cells=bytes(40000))
    fb, gb = msg.encode(frame), msg.encode(grid)

    def us(fn) -> float:
        return min(timeit.repeat(fn, number=20000, repeat=5)) / 20000 * 1e6

    return {"codec_frame_encode_us": us(lambda: msg.encode(frame)), "codec_frame_decode_us": us(lambda: msg.decode(fb, msg.Frame)),
            "codec_grid_encode_us": us(lambda: msg.encode(grid)), "codec_grid_decode_us": us(lambda: msg.decode(gb, msg.Grid)),
            "codec_frame_bytes": len(fb), "codec_grid_bytes": len(gb)}


def sim_step(cfg: DaslamConfig, steps: int = 5000, map_name: str = "env1") -> dict:
    """Per-step cost of the simulator service logic (motion, collision queries, 360-beam scan, frame encoding),
    random paper actions on ``map_name``, resets included (not timed)."""
    from daslam.sim.main import Simulator

    sim = Simulator(cfg)
    rng = np.random.default_rng(0)
    costs: list[float] = []
    episode = 0
    while len(costs) < steps:
        episode += 1
        sim.handle_reset(msg.SimReset(episode=episode, map=map_name, seed=episode, start_index=episode))
        for seq in range(1, 1001):
            v, w = ACTIONS[rng.integers(3)]
            t0 = time.perf_counter()
            frame, truth = sim.step(v, w, seq)
            msg.encode(frame)
            msg.encode(truth)
            costs.append(time.perf_counter() - t0)
            if frame.collided or len(costs) >= steps:
                break
    sim.close()
    return {"sim_step_ms_p50": 1e3 * statistics.median(costs), "sim_step_ms_p99": 1e3 * float(np.percentile(costs, 99)),
            "sim_beams": cfg.sim.lidar.beams}
