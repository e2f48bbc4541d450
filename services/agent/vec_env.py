"""A Stable-Baselines3 VecEnv over N worlds that steps them concurrently over one Zenoh session.

``step_wait`` first sends every world its command, then gathers every world's frame and SLAM state: the worlds
(separate sim and SLAM processes, possibly on other hosts) compute in parallel while this process waits. Everything
else (auto-reset with ``terminal_observation`` and ``TimeLimit.truncated`` in info, seeds, ``get_attr``/``env_method``,
``render_mode``) is SB3's :class:`DummyVecEnv` behaviour over :class:`~daslam.agent.env.ActiveSlamEnv` sub-envs.

One session per process, opened here (so after any fork), closed in :meth:`close` from the calling thread.
"""

from __future__ import annotations

import logging
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from daslam.shared.config import DaslamConfig
from daslam.shared.transport import ServiceUnavailable, open_session

from .env import ActiveSlamEnv

log = logging.getLogger("daslam.agent.vec_env")

def world_ids(n: int) -> list[str]:
    """The world ids ``daslam up --worlds n`` starts: w0 .. w{n-1}."""
    return [f"w{i}" for i in range(n)]


class LockstepVecEnv(DummyVecEnv):
    """:class:`DummyVecEnv` over :class:`ActiveSlamEnv` sub-envs that steps them concurrently: every world gets its
    command, then every world is gathered. Infos are new dicts each step, so they are returned as they are (SB3's
    deep copy of them cost about a tenth of a lock-step step). Works with any world client the sub-envs hold; the
    benchmark runs it over in-process worlds for the zero-transport limit, through the same adapter code."""

    recover = False
    service_errors = 0

    def step_wait(self) -> VecEnvStepReturn:
        envs: list[ActiveSlamEnv] = self.envs  # type: ignore[assignment]
        for env, action in zip(envs, self.actions):
            env.send(action)  # all worlds start computing ...
        for i, env in enumerate(envs):
            try:
                obs, self.buf_rews[i], terminated, truncated, self.buf_infos[i] = env.collect()  # ... then gather
            except ServiceUnavailable as exc:
                if not self.recover:
                    raise
                self.service_errors += 1
                log.warning("%s; ending that episode and resetting the world", exc)
                obs, terminated, truncated = self.buf_obs[None][i].copy(), False, True
                self.buf_rews[i], self.buf_infos[i] = 0.0, {**env.last_info, "service_error": str(exc)}
            self.buf_dones[i] = terminated or truncated
            self.buf_infos[i]["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[i]:
                self.buf_infos[i]["terminal_observation"] = obs
                obs, self.reset_infos[i] = env.reset()
            self._save_obs(i, obs)
        return self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones), list(self.buf_infos)


class ZenohVecEnv(LockstepVecEnv):
    """N :class:`ActiveSlamEnv` sub-envs, one per world, sharing one Zenoh session and stepped concurrently.

    ``seed`` seeds sub-env ``i`` with ``seed + i`` on the first reset (SB3's convention). With ``recover``, a world
    whose service dies mid-episode (the supervisor restarts it) ends that episode as truncated (its last observation
    as ``terminal_observation``, reward 0, ``info["service_error"]``) and is reset as soon as it is back; without it,
    the :class:`ServiceUnavailable` propagates. A world that does not come back within the deadline always raises.
    """

    def __init__(self, cfg: DaslamConfig, worlds: list[str], reward: str = "mc", map: str = "env1",
                 seed: int | None = None, router: str | None = None, max_episode_steps: int | None = None,
                 eta: float | None = None, recover: bool = False):
        if not worlds:
            raise ValueError("ZenohVecEnv needs at least one world")
        self.cfg = cfg
        self.recover = recover
        self.service_errors = 0
        self.router = router or cfg.zenoh.router_endpoint
        self.session = open_session(self.router, lease_ms=cfg.zenoh.lease_ms)
        try:
            fns = [lambda w=w: ActiveSlamEnv(router=self.router, world=w, reward=reward, map=map, config=cfg,
                                             max_episode_steps=max_episode_steps, eta=eta, session=self.session)
                   for w in worlds]
            super().__init__(fns)
        except BaseException:
            self.session.close()
            raise
        if seed is not None:
            self.seed(seed)
        self._closed = False

    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        for env in self.envs:
            env.close()
        self.session.close()
