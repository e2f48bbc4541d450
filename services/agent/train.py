"""Train a DA-SLAM agent with PPO (Stable-Baselines3, default hyper-parameters, as the paper).

Read it top to bottom (CleanRL style): the whole training is :func:`train`. The settings are the typed
:class:`daslam.shared.config.TrainConfig` section (``train:`` in a YAML config, ``--set train.field=value``, or the
``daslam train`` flags).

    daslam train --reward mc --map env1 --steps 6000000 --worlds 2 --out runs/train-mc

The run folder gets ``config.yaml`` (the resolved config, including ``train``), ``monitor.monitor.csv`` (one row per
episode of any world: reward, length, time, completeness, path length), ``tb/`` (TensorBoard), ``checkpoints/`` and
the final ``model.zip``. ``--resume CKPT`` continues a run toward the same total (``reset_num_timesteps=False``).
"""

from __future__ import annotations

import time
from datetime import datetime
from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.vec_env import VecMonitor

from daslam.shared.config import DaslamConfig, write_resolved
from daslam.supervisor import worlds_for

from .vec_env import ZenohVecEnv


def train(cfg: DaslamConfig, out: Path | None = None, resume: Path | None = None, connect: str | None = None,
          echo=print) -> dict:
    """Train per ``cfg.train``; returns a summary with the model path and the measured steps/s."""
    tc = cfg.train
    torch.set_num_threads(tc.torch_threads)  # 2 threads on 2 cores made PPO 15x slower here

    # 1. The run folder, with the resolved configuration first (a crashed run still says what it was).
    run_dir = Path(out or Path("runs") / datetime.now().strftime(f"train-{tc.reward}-%Y%m%d-%H%M%S"))
    run_dir.mkdir(parents=True, exist_ok=True)
    write_resolved(cfg, run_dir)
    if resume is not None and not Path(resume).is_file():
        raise FileNotFoundError(f"--resume {resume}: no such checkpoint")

    # 2. Worlds: a given router, a running `daslam up`, or our own router + worlds (stopped at the end).
    with worlds_for(cfg, tc.worlds, connect, run_dir, echo=echo) as (endpoint, worlds):
        # 3. The vectorised env: one sub-env per world, stepped concurrently; episode stats in a Monitor CSV.
        venv = ZenohVecEnv(cfg, worlds, reward=tc.reward, map=tc.map, seed=tc.seed, router=endpoint, recover=True)
        env = VecMonitor(venv, filename=str(run_dir / "monitor"), info_keywords=("completeness", "path_length_m"))
        try:
            # 4. The model: SB3 defaults (the paper), or a checkpoint to continue; `train.ppo` overrides apply to
            #    a resumed model too (SB3 sets them before it rebuilds the rollout buffer).
            if resume is not None:
                model = PPO.load(resume, env=env, device="cpu", tensorboard_log=str(run_dir / "tb"), **tc.ppo)
                echo(f"resuming {resume} at {model.num_timesteps} of {tc.total_timesteps} steps"
                     + (f" with {tc.ppo}" if tc.ppo else ""))
                if tc.reset_policy_head:
                    reset_policy_head(model)
                    echo("policy head re-initialised (a uniform policy on the learnt features and critic)")
                if tc.policy_head_scale != 1.0:
                    scale_policy_head(model, tc.policy_head_scale)
                    echo(f"policy head scaled by {tc.policy_head_scale} (softer, the same deterministic choices)")
            else:
                model = PPO("MlpPolicy", env, seed=tc.seed, device="cpu", tensorboard_log=str(run_dir / "tb"),
                            verbose=0, **tc.ppo)

            # 5. Callbacks. CheckpointCallback's save_freq counts vec-env calls (one call = `worlds` steps).
            checkpoints = CheckpointCallback(save_freq=max(tc.checkpoint_every_steps // tc.worlds, 1),
                                             save_path=str(run_dir / "checkpoints"), name_prefix=f"ppo_{tc.reward}")
            callbacks = CallbackList([checkpoints, EpisodeMetrics()])

            # 6. Learn toward the total (a resumed run only does what is left; PPO finishes its last rollout).
            start_steps = model.num_timesteps
            remaining = tc.total_timesteps - start_steps
            t0 = time.perf_counter()
            try:
                if remaining > 0:
                    model.learn(total_timesteps=remaining, callback=callbacks, progress_bar=tc.progress_bar,
                                reset_num_timesteps=resume is None, tb_log_name="ppo")
            except KeyboardInterrupt:  # Ctrl-C: keep what was learnt; --resume it later
                model.save(run_dir / "interrupted.zip")
                echo(f"interrupted at {model.num_timesteps} steps; saved {run_dir / 'interrupted.zip'}")
                raise
            wall_s = time.perf_counter() - t0

            # 7. The final model, next to the config that made it.
            model_path = run_dir / "model.zip"
            model.save(model_path)
            done = model.num_timesteps - start_steps
            return {"model": str(model_path), "run_dir": str(run_dir), "reward": tc.reward, "map": tc.map,
                    "worlds": tc.worlds, "timesteps": int(model.num_timesteps), "wall_time_s": wall_s,
                    "steps_per_s": done / wall_s if wall_s > 0 else 0.0, "service_errors": venv.service_errors}
        finally:
            env.close()


def reset_policy_head(model: PPO) -> None:
    """Re-initialise the policy's last layer (``action_net``) as SB3 builds it (orthogonal, gain 0.01: a nearly
    uniform policy) and drop its optimiser moments; the shared features, the value net and the step count stay.

    Why: a PPO policy whose softmax has saturated (an action at probability ~1) never samples the alternatives,
    so neither the clipped objective nor an entropy bonus (whose gradient vanishes at saturation) can move it.
    Resetting the last layers is the remedy of Nikishin et al., "The Primacy Bias in Deep Reinforcement
    Learning" (ICML 2022). See docs/agents.md, "Training protocol"."""
    head = model.policy.action_net
    torch.nn.init.orthogonal_(head.weight, gain=0.01)
    torch.nn.init.zeros_(head.bias)
    _forget_moments(model, head)


def scale_policy_head(model: PPO, factor: float) -> None:
    """Multiply the policy's last layer by ``factor``: every logit gap shrinks by it, so a saturated softmax samples
    its alternatives again while the deterministic (argmax) policy stays the same. Its optimiser moments go, as
    in :func:`reset_policy_head`. The gentler remedy: the learnt behaviour is kept and only exploration returns."""
    head = model.policy.action_net
    with torch.no_grad():
        head.weight.mul_(factor)
        head.bias.mul_(factor)
    _forget_moments(model, head)


def _forget_moments(model: PPO, module: torch.nn.Module) -> None:
    """Drop Adam's moments of ``module``'s parameters: they describe the layer as it was."""
    for p in module.parameters():
        model.policy.optimizer.state.pop(p, None)


class EpisodeMetrics(BaseCallback):
    """Log the mean end-of-episode completeness and path length (Monitor info keywords) to TensorBoard."""

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        for key in ("completeness", "path_length_m"):
            values = [ep[key] for ep in self.model.ep_info_buffer if key in ep]
            if values:
                self.logger.record(f"rollout/ep_{key}_mean", float(np.mean(values)))
