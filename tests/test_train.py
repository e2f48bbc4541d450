"""Training smoke run (2 worlds, real services), resume, evaluation and the main job's function."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daslam.agent import evaluate as evaluate_mod
from daslam.agent.evaluate import AgentNotFound, resolve_agent
from daslam.launch import free_endpoint
from daslam.maps import load_map
from daslam.shared import config as config_mod

pytestmark = pytest.mark.integration


def daslam(*args: str, tmp: Path, timeout: float = 240.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "DASLAM_STATE_DIR": str(tmp / "state")}  # never reuse a user's `daslam up`
    env.pop("DASLAM_CONFIG", None)
    return subprocess.run([sys.executable, "-m", "daslam", *args], capture_output=True, text=True, env=env,
                          timeout=timeout, cwd=tmp)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """2048 PPO steps over 2 worlds (4 rollouts of 256 per world), services started by the command itself."""
    tmp = tmp_path_factory.mktemp("train")
    res = daslam("train", "--reward", "mc", "--map", "env1", "--steps", "2048", "--worlds", "2", "--out", "run",
                 "--set", "train.ppo.n_steps=256", "--set", "train.checkpoint_every_steps=1024",
                 "--set", "train.progress_bar=false", tmp=tmp)
    assert res.returncode == 0, res.stdout + res.stderr
    return tmp / "run"


def test_training_writes_a_model_that_loads_and_acts(trained):
    from stable_baselines3 import PPO

    for name in ("model.zip", "config.yaml", "monitor.monitor.csv"):
        assert (trained / name).is_file(), name
    assert list((trained / "tb").glob("ppo_*/events.out.tfevents.*")), "TensorBoard logs"
    ckpts = sorted((trained / "checkpoints").glob("ppo_mc_*_steps.zip"))
    assert [c.name for c in ckpts] == ["ppo_mc_1024_steps.zip", "ppo_mc_2048_steps.zip"]
    cfg = config_mod.load(trained / "config.yaml", environ={})
    assert cfg.train.reward == "mc" and cfg.train.worlds == 2 and cfg.train.total_timesteps == 2048
    with open(trained / "monitor.monitor.csv") as f:
        assert f.readline().startswith("#")  # the Monitor's JSON header line
        rows = list(csv.DictReader(f))
    assert rows and {"r", "l", "t", "completeness", "path_length_m"} <= set(rows[0])
    model = PPO.load(trained / "model.zip", device="cpu")
    assert model.num_timesteps == 2048
    action, _ = model.predict(np.zeros(9, dtype=np.float32), deterministic=True)
    assert int(action) in (0, 1, 2)


def test_resume_continues_toward_the_total(trained, tmp_path):
    from stable_baselines3 import PPO

    ckpt = trained / "checkpoints" / "ppo_mc_1024_steps.zip"
    res = daslam("train", "--reward", "mc", "--map", "env1", "--steps", "1536", "--worlds", "1", "--out", "resumed",
                 "--resume", str(ckpt), "--set", "train.progress_bar=false", "--set", "train.ppo.ent_coef=0.02",
                 tmp=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    model = PPO.load(tmp_path / "resumed" / "model.zip", device="cpu")
    assert model.num_timesteps == 1024 + 512  # two more rollouts of 256 with 1 world, reset_num_timesteps=False
    assert model.ent_coef == 0.02 and model.n_steps == 256  # the override applies; the rest is the checkpoint's


def test_eval_writes_json_maps_and_trajectories(trained, tmp_path):
    res = daslam("eval", "--agent", str(trained / "model.zip"), "--map", "env2", "--runs", "2", "--budget", "4",
                 "--out", "ev", "--json", "ev.json", tmp=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    report = json.loads((tmp_path / "ev.json").read_text())
    s = report["summary"]
    for key in ("path_length_m", "time_s", "avg_entropy", "completeness", "completeness_literal"):
        assert key in s and f"{key}_std" in s
    assert s["runs"] == 2 and s["collisions"] in (0, 1, 2) and report["reward"] == "mc"
    runs = report["runs"]
    assert [r["seed"] for r in runs] == [0, 1] and [r["start_index"] for r in runs] == [0, 1]
    assert runs[0]["start_pose"] != runs[1]["start_pose"], "start poses cycle through the map's list"
    for r in runs:
        assert r["end"] in ("collision", "coverage", "budget") and r["time_s"] <= 4.0 + 1e-9
        assert 0 < r["completeness"] <= 1
    run0 = tmp_path / "ev" / "run-00"
    m = load_map(run0 / "map.yaml")  # map_server format, readable by our (and ROS') loader
    assert m.occupied.any() and m.free.any()
    tum = np.loadtxt(run0 / "truth.tum")
    assert tum.shape[1] == 8 and len(tum) == runs[0]["steps"] + 1
    assert np.loadtxt(run0 / "estimate.tum").shape == tum.shape
    assert (run0 / "map.png").stat().st_size > 1000


def test_in_process_eval_gives_the_same_runs_as_over_zenoh(trained, tmp_path):
    args = ("eval", "--agent", str(trained / "model.zip"), "--map", "env1", "--runs", "2", "--budget", "6",
            "--seed", "3")
    over_zenoh = daslam(*args, "--json", "zenoh.json", tmp=tmp_path)
    in_process = daslam(*args, "--in-process", "--out", "ip", "--json", "ip.json", tmp=tmp_path)
    assert over_zenoh.returncode == 0, over_zenoh.stdout + over_zenoh.stderr
    assert in_process.returncode == 0, in_process.stdout + in_process.stderr
    a, b = (json.loads((tmp_path / f).read_text())["runs"] for f in ("zenoh.json", "ip.json"))
    for ra, rb in zip(a, b, strict=True):
        ra.pop("wall_time_s"), rb.pop("wall_time_s")
        assert ra == rb and ra["steps"] > 0
    assert (tmp_path / "ip" / "run-01" / "map.png").is_file()  # the grid comes from the in-process SLAM
    assert not (tmp_path / "ip" / "services").exists()  # and no services were started
    refused = daslam(*args, "--in-process", "--connect", "tcp/127.0.0.1:1", tmp=tmp_path)
    assert refused.returncode != 0 and "--in-process runs without services" in refused.stdout + refused.stderr


def test_main_job_writes_a_png(trained, tmp_path):
    cfg = config_mod.load(overrides={"zenoh": {"router_endpoint": free_endpoint()}}, environ={})
    out = evaluate_mod.main_job(cfg, map_name="env2", agent=str(trained / "model.zip"), budget_s=3.0,
                                out=tmp_path / "job", echo=lambda *_: None)
    assert Path(out["png"]).is_file() and out["time_s"] <= 3.0 + 1e-9 and "completeness" in out


def test_missing_shipped_model_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(evaluate_mod, "models_dir", lambda: tmp_path)
    with pytest.raises(AgentNotFound, match="daslam train --reward mc"):
        resolve_agent("mc")
    with pytest.raises(AgentNotFound, match="no such file"):
        resolve_agent(str(tmp_path / "x.zip"))
    (tmp_path / "y.zip").write_bytes(b"")
    with pytest.raises(AgentNotFound, match="--reward"):
        resolve_agent(str(tmp_path / "y.zip"))


def test_eval_of_a_missing_shipped_model_exits_non_zero(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from daslam.cli import app

    monkeypatch.setattr(evaluate_mod, "models_dir", lambda: tmp_path)  # a checkout without shipped models
    res = CliRunner().invoke(app, ["eval", "--agent", "ub", "--map", "env2"])
    assert res.exit_code == 1 and "ub.zip is missing" in res.output.replace("\n", "")


def test_eval_record_writes_every_services_recording(trained, tmp_path):
    from daslam import replay
    from daslam.shared import entities as ent

    out = tmp_path / "eval"
    res = daslam("eval", "--agent", str(trained / "model.zip"), "--map", "env1", "--runs", "1", "--budget", "3",
                 "--out", str(out), "--record", tmp=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    summary = replay.summarize(out)
    assert {"agent-w0.rrd", "sim-w0.rrd", "slam-w0.rrd"} <= set(summary["files"])
    agent = summary["files"]["agent-w0.rrd"]["entities"]
    assert any(path.startswith(f"/w0") and "reward" in path for path in agent), sorted(agent)


def test_reset_policy_head_makes_a_saturated_policy_uniform_and_keeps_the_rest():
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import PPO

    from daslam.agent.train import reset_policy_head

    env = gym.make("CartPole-v1")
    model = PPO("MlpPolicy", env, device="cpu", seed=0, n_steps=64, batch_size=32, n_epochs=1)
    model.learn(64)  # the optimiser now holds moments for every parameter
    with torch.no_grad():
        model.policy.action_net.weight.fill_(5.0)  # saturate: one action at probability ~1 everywhere
    obs = torch.as_tensor(np.stack([env.observation_space.sample() for _ in range(32)]))
    kept = {n: p.detach().clone() for n, p in model.policy.named_parameters() if not n.startswith("action_net")}
    value_before = model.policy.predict_values(obs).detach()

    reset_policy_head(model)

    probs = model.policy.get_distribution(obs).distribution.probs.detach().numpy()
    assert np.allclose(probs, 0.5, atol=0.05)
    assert all(torch.equal(p, kept[n]) for n, p in model.policy.named_parameters() if n in kept)
    assert torch.equal(model.policy.predict_values(obs).detach(), value_before)
    assert not any(p in model.policy.optimizer.state for p in model.policy.action_net.parameters())
    model.learn(64)  # and it still trains


def test_scale_policy_head_softens_a_saturated_policy_and_keeps_its_choices():
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO

    from daslam.agent.train import scale_policy_head

    env = gym.make("CartPole-v1")
    model = PPO("MlpPolicy", env, device="cpu", seed=0, n_steps=64, batch_size=32, n_epochs=1)
    model.learn(64)
    with torch.no_grad():
        model.policy.action_net.weight.mul_(10.0)
        model.policy.action_net.bias.copy_(torch.tensor([12.0, 0.0]))  # saturated: action 0 at probability ~1
    obs = torch.randn(64, 4, generator=torch.Generator().manual_seed(0))  # CartPole-scale states, seeded
    before = model.policy.get_distribution(obs).distribution
    scale_policy_head(model, 0.1)
    after = model.policy.get_distribution(obs).distribution
    gap = lambda d: d.logits[:, 0] - d.logits[:, 1]  # noqa: E731
    assert torch.allclose(gap(after), 0.1 * gap(before), atol=1e-5)  # every logit gap shrinks by the factor
    assert torch.equal(before.probs.argmax(-1), after.probs.argmax(-1))  # the same deterministic policy
    assert before.probs.max(-1).values.min() > 0.99  # it was saturated ...
    assert after.entropy().mean() > 2 * before.entropy().mean()  # ... and explores again
    assert not any(p in model.policy.optimizer.state for p in model.policy.action_net.parameters())
