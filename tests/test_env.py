"""The Active-SLAM env and the vectorised env: logic on a fake world, then both env checkers on live services."""

from __future__ import annotations

import math
import time

import gymnasium as gym
import numpy as np
import pytest

from daslam.agent import env as env_mod
from daslam.agent.env import ACTIONS, ENV_ID, ActiveSlamEnv, EnvError, beam_indices, ub_reward
from daslam.agent.vec_env import ZenohVecEnv
from daslam.agent.world_client import ResetOutcome, StepOutcome
from daslam.launch import Launch, free_endpoint
from daslam.shared import config as config_mod
from daslam.shared import messages as msg
from daslam.shared.transport import ServiceUnavailable

GEOM = msg.ScanGeometry(0.0, 2 * math.pi / 360, 0.12, 3.5, 360)


# --- a fake world: scripted completeness, d_opt and collisions -----------------------------------------------
class FakeClient:
    """Stands in for WorldClient: each step raises completeness by 1% of the observable cells."""

    def __init__(self, collide_at: int | None = None, d_opt: float = 1e-3):
        self.episode, self.seq = 0, 0
        self.collide_at, self.d_opt = collide_at, d_opt
        self.sent: list[tuple[float, float]] = []
        self.resets: list[dict] = []
        self.ranges = np.full(360, np.inf, dtype="<f4")
        self.ranges[[0, 45, 90, 315, 270]] = [0.35, 0.7, 1.75, 3.5, np.inf]

    def wait_ready(self, timeout_s=None):
        pass

    def _frame(self, collided=False):
        return msg.Frame(episode=self.episode, seq=self.seq, sim_time_s=0.1 * self.seq, odom_x_m=0.0, odom_y_m=0.0,
                         odom_theta_rad=0.0, v_mps=0.0, w_radps=0.0, collided=collided, geometry=GEOM,
                         ranges=msg.f32_bytes(self.ranges))

    def _state(self):
        c = 0.2 + 0.01 * self.seq
        cov = (self.d_opt, 0, 0, 0, self.d_opt, 0, 0, 0, self.d_opt)
        return msg.SlamState(episode=self.episode, seq=self.seq, sim_time_s=0.1 * self.seq, x_m=0.1 * self.seq,
                             y_m=0.0, theta_rad=0.0, cov=cov, d_opt=self.d_opt, entropy=-10.0 + self.seq,
                             completeness=c, completeness_literal=c / 2, keyframes=1, loop_closures=0)

    def reset(self, map_name, seed, start_index=0, start_pose=None, random_start_clearance_m=None):
        self.episode += 1
        self.seq = 0
        self.resets.append({"map": map_name, "seed": seed, "start_index": start_index, "start_pose": start_pose,
                            "random_start_clearance_m": random_start_clearance_m})
        sim = msg.SimResetReply(episode=self.episode, ok=True, start_pose=(0.0, 0.0, 0.0))
        return ResetOutcome(sim, self._frame(), self._state())

    def send(self, v, w):
        self.seq += 1
        self.sent.append((v, w))

    def gather(self):
        truth = msg.Truth(episode=self.episode, seq=self.seq, sim_time_s=0.1 * self.seq, x_m=0.1 * self.seq, y_m=0.0,
                          theta_rad=0.0, clearance_m=1.0)
        return StepOutcome(self._frame(collided=self.seq == self.collide_at), truth, self._state())

    def close(self):
        pass


def fake_env(reward="mc", **kw):
    cfg = config_mod.load(environ={})
    client = FakeClient(**{k: kw.pop(k) for k in ("collide_at", "d_opt") if k in kw})
    return ActiveSlamEnv(reward=reward, config=cfg, client=client, **kw), client


def test_registered_with_gymnasium():
    spec = gym.spec(ENV_ID)
    assert spec.entry_point == "daslam.agent.env:ActiveSlamEnv"


def test_observed_beams_are_0_45_90_315_270():
    assert beam_indices(GEOM).tolist() == [0, 45, 90, 315, 270]


def test_observation_layout_and_normalisation():
    env, client = fake_env("mc")
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (9,) and obs in env.observation_space
    np.testing.assert_allclose(obs[:5], [0.1, 0.2, 0.5, 1.0, 1.0], rtol=1e-6)  # inf reads 1.0
    assert obs[5:8].tolist() == [0, 0, 0]  # no previous action after a reset
    assert obs[8] == pytest.approx(0.1)  # completeness_literal, the deployable one
    obs, *_ = env.step(2)
    assert obs[5:8].tolist() == [0, 0, 1] and client.sent == [ACTIONS[2]] == [(0.05, -0.3)]
    assert obs[8] == pytest.approx(0.105)


def test_ub_observation_is_the_scaled_entropy():
    env, _ = fake_env("ub")
    obs, _ = env.reset(seed=0)
    assert obs[8] == pytest.approx(-10.0 / 20.0) and obs in env.observation_space


def test_mc_reward_is_completeness_gain_in_percent_and_collision_terminates():
    env, _ = fake_env("mc", collide_at=3)
    env.reset(seed=0)
    _, r, term, trunc, info = env.step(0)
    assert r == pytest.approx(1.0) and not term and not trunc  # 1% of the observable cells per step
    assert info["completeness"] == pytest.approx(0.21) and info["path_length_m"] == pytest.approx(0.1)
    env.step(0)
    _, r, term, trunc, info = env.step(0)
    assert r == -100.0 and term and not trunc and info["collided"] and info["reward_term"] == pytest.approx(1.0)
    with pytest.raises(EnvError, match="reset"):
        env.step(0)


def test_ub_reward_and_truncation():
    env, _ = fake_env("ub", d_opt=0.005, eta=0.01, max_episode_steps=4)
    env.reset(seed=0)
    rewards, trunc = [], False
    for _ in range(4):
        _, r, term, trunc, _ = env.step(1)
        rewards.append(r)
    assert trunc and not term
    assert rewards == pytest.approx([1 + math.tanh(0.01 / 0.005)] * 4)
    assert ub_reward(0.005, 1.0) == pytest.approx(2.0)  # eta = 1 saturates at this SLAM's f(Sigma)
    assert ub_reward(0.0, 1.0) == 2.0 and ub_reward(math.inf, 1.0) == 1.0


def test_reset_draws_start_and_sim_seed_from_np_random_reproducibly():
    env, client = fake_env()
    env.reset(seed=7)
    env.reset()
    env.reset(seed=7)
    env.reset()
    a, b, c, d = client.resets
    assert a == c and b == d and a != b
    env.reset(options={"start_index": 3, "map": "env3"})
    assert client.resets[-1]["start_index"] == 3 and client.resets[-1]["map"] == "env3"


def test_random_starts_come_from_the_sim_reproducibly_and_listed_starts_stay_available():
    from daslam.inprocess import InProcessWorld
    from daslam.maps import load_map

    cfg = config_mod.load(environ={}, overrides={"agent": {"start": "random"}})
    env = ActiveSlamEnv(reward="mc", map="env1", config=cfg, client=InProcessWorld(cfg))
    m = load_map("env1")
    starts = [env.reset(seed=s)[1]["start_pose"] for s in (1, 2, 3, 1)]
    assert starts[0] == starts[3] and len(set(starts[:3])) == 3
    for x, y, _ in starts:
        assert m.clearance_at(x, y) >= cfg.agent.random_start_clearance_m
        assert tuple(round(v, 6) for v in (x, y)) not in {p[:2] for p in m.start_poses}
    _, info = env.reset(options={"start_index": 1})
    assert info["start_pose"] == pytest.approx(m.start_poses[1])
    obs, _, term, trunc, info = env.step(0)
    assert obs in env.observation_space and 0 < info["completeness"] <= 1


def test_invalid_arguments_are_refused():
    with pytest.raises(ValueError, match="reward"):
        ActiveSlamEnv(reward="xx", config=config_mod.load(environ={}))
    env, _ = fake_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Discrete"):
        env.step(5)


def test_unreachable_router_is_named():
    cfg = config_mod.load(environ={})
    endpoint = free_endpoint()
    env = ActiveSlamEnv(router=endpoint, config=cfg)
    with pytest.raises(ServiceUnavailable, match=endpoint.split("/")[1]):
        env.reset(seed=0)
    env.close()
    env.close()  # closing twice is allowed


# --- live services -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def services(tmp_path_factory):
    """A router and two worlds (sim + slam each) for the whole module: ``(cfg, launch)``."""
    cfg = config_mod.load(overrides={"zenoh": {"router_endpoint": free_endpoint(), "wait_timeout_s": 60.0},
                                     "agent": {"step_timeout_s": 20.0}}, environ={})
    with Launch(cfg, tmp_path_factory.mktemp("env-services")) as ln:
        ln.router()
        for w in ("w0", "w1"):
            ln.service("sim", w)
            ln.service("slam", w)
        ln.wait_ready()
        yield cfg, ln


@pytest.fixture()
def worlds(services):
    return services[0]


@pytest.mark.integration
def test_both_env_checkers_pass_against_live_services(worlds):
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    for reward in ("mc", "ub"):
        env = gym.make(ENV_ID, router=worlds.zenoh.router_endpoint, world="w0", reward=reward, map="env1",
                       config=worlds)
        try:
            gym_check(env.unwrapped)  # also renders rgb_array and makes/closes fresh envs from the spec
            sb3_check(env.unwrapped, warn=True)
            obs, _ = env.reset(seed=5)
            assert obs in env.observation_space
        finally:
            env.close()


@pytest.mark.integration
def test_render_gives_the_slam_grid(worlds):
    env = ActiveSlamEnv(router=worlds.zenoh.router_endpoint, world="w1", map="env1", config=worlds,
                        render_mode="rgb_array")
    try:
        env.reset(seed=1)
        for _ in range(5):
            env.step(0)
        img = env.render()
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
        assert (img == 205).all(axis=2).any() and (img[..., 0] == 255).any()  # unknown cells and the red path
    finally:
        env.close()


@pytest.mark.integration
def test_vec_env_steps_worlds_concurrently_with_sb3_auto_reset(worlds):
    venv = ZenohVecEnv(worlds, ["w0", "w1"], reward="mc", map="env1", seed=3, max_episode_steps=6)
    try:
        assert venv.get_attr("render_mode") == [None, None] and venv.num_envs == 2
        obs = venv.reset()
        assert obs.shape == (2, 9) and obs.dtype == np.float32
        t0 = time.perf_counter()
        for k in range(6):
            obs, rew, dones, infos = venv.step(np.array([0, 1]))
        assert dones.all(), "truncation at max_episode_steps ends both episodes on the 6th step"
        for info in infos:
            assert info["TimeLimit.truncated"] and info["terminal_observation"].shape == (9,)
            assert info["steps"] == 6 and 0 < info["completeness"] <= 1
        assert (obs[:, 5:8] == 0).all(), "the returned obs is the first of the next episode"
        assert infos[0]["world"] == "w0" and infos[1]["world"] == "w1"
        assert time.perf_counter() - t0 < 30
    finally:
        venv.close()


@pytest.mark.integration
def test_a_world_that_is_not_there_is_named_within_the_deadline(worlds):
    cfg = worlds.model_copy(update={"zenoh": worlds.zenoh.model_copy(update={"wait_timeout_s": 1.5})})
    env = ActiveSlamEnv(router=worlds.zenoh.router_endpoint, world="nowhere", config=cfg)
    t0 = time.monotonic()
    with pytest.raises(ServiceUnavailable, match="nowhere"):
        env.reset(seed=0)
    assert time.monotonic() - t0 < 10
    env.close()


@pytest.mark.integration
def test_vec_env_recovers_a_world_whose_sim_died(services):
    """With recover=True (training), a dead sim ends that world's episode; the others go on; it resets when back."""
    import signal

    worlds, ln = services
    venv = ZenohVecEnv(worlds, ["w0", "w1"], reward="mc", map="env1", seed=0, recover=True)
    try:
        venv.reset()
        venv.step(np.array([0, 0]))
        sim = next(p for p in ln.procs if p.name == "sim-w1")
        sim.popen.send_signal(signal.SIGKILL)
        sim.popen.wait(10)
        ln.procs.remove(sim)
        ln.service("sim", "w1")  # what supervisord does; the reset inside step() waits for its token
        obs, rew, dones, infos = venv.step(np.array([1, 1]))
        assert dones.tolist() == [False, True] and "sim service died" in infos[1]["service_error"]
        assert infos[1]["TimeLimit.truncated"] and infos[1]["terminal_observation"].shape == (9,)
        assert venv.service_errors == 1 and (obs[1, 5:8] == 0).all()
        obs, rew, dones, infos = venv.step(np.array([0, 0]))
        assert not dones.any() and infos[1]["steps"] == 1
    finally:
        venv.close()


def test_module_exports():
    assert env_mod.OBS_SIZE == 9 and len(ACTIONS) == 3
