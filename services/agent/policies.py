"""Hand-made policies and the f(Sigma) measurement behind the UB reward's eta (docs/agents.md).

    python -m daslam.agent.policies env1 --steps 1000 --seed 1    # f(Sigma) over one reflex-driven episode
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from tempfile import mkdtemp

import numpy as np

from daslam.shared.config import DaslamConfig

from .env import ub_reward


class RandomPolicy:
    """Uniform over the three actions; ``predict`` mirrors SB3's signature."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def predict(self, obs, deterministic: bool = True):
        return int(self.rng.integers(3)), None


def measure_f_sigma(cfg: DaslamConfig, map_name: str = "env1", steps: int = 1000, seed: int = 1,
                    start_index: int = 0) -> dict:
    """Drive one episode with the reflex driver of ``daslam run`` (full scan) and report f(Sigma) = d_opt, entropy
    and the UB reward term for eta = 1 and eta = 0.01. Starts its own router and world."""
    from daslam.launch import Launch, free_endpoint
    from daslam.shared.transport import open_session

    from .demo import reflex
    from .world_client import WorldClient

    cfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"router_endpoint": free_endpoint()})})
    d_opt, entropy = [], []
    with Launch(cfg, Path(mkdtemp(prefix="daslam-fsigma-"))) as launch:
        launch.router()
        launch.service("sim")
        launch.service("slam")
        launch.wait_ready()
        with open_session(cfg.zenoh.router_endpoint) as session:
            client = WorldClient(session, cfg.world, with_slam=True, timeout_s=cfg.agent.step_timeout_s)
            try:
                client.wait_ready()
                frame = client.reset(map_name, seed, start_index=start_index).frame
                collided = False
                for _ in range(steps):
                    out = client.step(*reflex(frame.ranges_array(), frame.geometry.range_max_m))
                    frame = out.frame
                    d_opt.append(out.state.d_opt)
                    entropy.append(out.state.entropy)
                    if frame.collided:
                        collided = True
                        break
            finally:
                client.close()
    d = np.array(d_opt)
    u1 = [ub_reward(v, 1.0) for v in d]
    u2 = [ub_reward(v, 0.01) for v in d]
    return {"map": map_name, "seed": seed, "steps": len(d), "collided": collided,
            "f_sigma_min": float(d.min()), "f_sigma_median": float(np.median(d)), "f_sigma_max": float(d.max()),
            "entropy_min": float(min(entropy)), "entropy_max": float(max(entropy)),
            "ub_eta1_min": float(min(u1)), "ub_eta1_max": float(max(u1)),
            "ub_eta0.01_min": float(min(u2)), "ub_eta0.01_max": float(max(u2)),
            "eta1_saturated": bool(math.isclose(min(u1), 2.0))}


def main() -> None:
    from daslam.shared import config as config_mod

    p = argparse.ArgumentParser(description=measure_f_sigma.__doc__)
    p.add_argument("map", nargs="?", default="env1")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    print(json.dumps(measure_f_sigma(config_mod.load(), args.map, args.steps, args.seed), indent=2))


if __name__ == "__main__":
    main()
