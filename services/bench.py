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


# --- transport -----------------------------------------------------------------------------------------------
def pong_main(endpoint: str) -> None:
    """The far end of the ping-pong: echo every ping as a pong (run in its own process)."""
    import queue

    from daslam.shared import keys
    from daslam.shared.transport import open_session

    q: queue.SimpleQueue = queue.SimpleQueue()
    with open_session(endpoint) as session:
        pub = session.declare_publisher(keys.bench_ping("pong"), express=True)
        sub = session.declare_subscriber(keys.bench_ping("ping"), lambda s: q.put(s.payload.to_bytes()))
        token = session.liveliness().declare_token(keys.alive("_bench", "pong"))
        while (data := q.get()) != b"stop":
            pub.put(data)  # from the main thread, as every service does
        token.undeclare()
        sub.undeclare()
        pub.undeclare()


def zenoh_rtt(endpoint: str, rounds: int = 2000) -> dict:
    """Median round trip of a small message between two processes through the router (microseconds)."""
    import queue
    import subprocess
    import sys

    import zenoh

    from daslam.shared import keys
    from daslam.shared.transport import open_session, wait_alive

    proc = subprocess.Popen([sys.executable, "-c", f"from daslam.bench import pong_main; pong_main({endpoint!r})"])
    q: queue.SimpleQueue = queue.SimpleQueue()
    try:
        with open_session(endpoint) as session:
            wait_alive(session, [keys.alive("_bench", "pong")], 20.0)
            pub = session.declare_publisher(keys.bench_ping("ping"), express=True,
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            sub = session.declare_subscriber(keys.bench_ping("pong"), lambda s: q.put(s.payload.to_bytes()))
            payload = bytes(64)
            times = []
            for i in range(rounds + 100):
                t0 = time.perf_counter()
                pub.put(payload)
                q.get(timeout=5.0)
                if i >= 100:  # warm-up
                    times.append(time.perf_counter() - t0)
            pub.put(b"stop")
            sub.undeclare()
            pub.undeclare()
    finally:
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
    return {"zenoh_rtt_us": 1e6 * statistics.median(times)}


# --- compute limits ------------------------------------------------------------------------------------------
def random_policy_steps(world, steps: int, map_name: str = "env1", max_episode_steps: int = 1000,
                        seed: int = 0) -> float:
    """Steps/s of a random paper-action policy on ``world`` (InProcessWorld or WorldClient), resets included."""
    rng = np.random.default_rng(seed)
    done, episode = 0, 0
    t0 = time.perf_counter()
    while done < steps:
        world.reset(map_name, seed=episode, start_index=episode)
        episode += 1
        for _ in range(max_episode_steps):
            out = world.step(*ACTIONS[rng.integers(3)])
            done += 1
            if out.frame.collided or done >= steps:
                break
    return done / (time.perf_counter() - t0)


def inprocess(cfg: DaslamConfig, steps: int) -> dict:
    """The zero-transport limit: the same sim and SLAM logic in one process."""
    from daslam.inprocess import InProcessWorld

    world = InProcessWorld(cfg)
    try:
        return {"inprocess_steps_per_s": random_policy_steps(world, steps)}
    finally:
        world.close()


def learner_ceiling(steps: int) -> dict:
    """PPO (SB3 defaults) on a zero-cost env with the ActiveSlam spaces, 2 in-process envs, one torch thread."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from daslam.agent.env import OBS_SIZE

    torch.set_num_threads(1)

    class ZeroCost(gym.Env):
        observation_space = gym.spaces.Box(0.0, 1.0, (OBS_SIZE,), np.float32)
        action_space = gym.spaces.Discrete(3)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(OBS_SIZE, np.float32), {}

        def step(self, action):
            self.t += 1
            return np.zeros(OBS_SIZE, np.float32), 0.0, False, self.t >= 1000, {}

    env = DummyVecEnv([ZeroCost, ZeroCost])
    model = PPO("MlpPolicy", env, seed=0, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    rate = model.num_timesteps / (time.perf_counter() - t0)
    env.close()
    return {"learner_ceiling_steps_per_s": rate}
