"""Evaluate an agent on a map (``daslam eval``) and the main job (``daslam run``).

Each run has its own seed (``eval.seed + i``), starts at the map's start pose ``i`` (cycled through the map's list),
acts with the deterministic policy and ends at a collision, at full coverage (``eval.full_coverage`` = 99% of the
observable cells known) or when the simulated-time budget (``eval.budget_s`` = 1500 s) is used up.

The JSON is ``{"summary": {...}, "runs": [...]}``. Summary: the mean (and a ``_std`` twin) of ``path_length_m``
(ground truth), ``time_s`` (simulated), ``avg_entropy`` (mean pose entropy over the run's steps, nats),
``completeness`` (fraction of observable cells), ``completeness_literal`` (fraction of all grid cells), ``ate_m``
(RMSE of the SLAM positions against the truth), plus ``collisions`` (runs that ended in one) and ``runs``.
With ``--out`` every run leaves ``run-NN/map.yaml`` + ``map.pgm`` (the final SLAM map, map_server format),
``truth.tum`` and ``estimate.tum`` (TUM trajectories: ``t x y z qx qy qz qw``) and ``map.png``.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from datetime import datetime
from pathlib import Path

import numpy as np

from daslam.shared import messages as msg
from daslam.shared import metrics
from daslam.shared.config import DaslamConfig, write_resolved

def models_dir() -> Path:
    """The shipped models' folder (``models/`` of the checkout, or the installed ``daslam.models`` package)."""
    import daslam.models

    return Path(daslam.models.__file__).resolve().parent


class AgentNotFound(FileNotFoundError):
    """The agent to evaluate does not exist; the text says how to make it."""


def resolve_agent(agent: str, reward: str | None = None) -> tuple[Path, str]:
    """``(model path, reward kind)`` for ``mc``, ``ub`` (the shipped models) or a ``.zip`` path.

    The reward kind (which decides the observation's last entry) is ``reward`` if given, else the ``train.reward`` of
    the config beside the model (``<name>.yaml``, or ``config.yaml`` in its folder or the folder above)."""
    if agent in ("mc", "ub"):
        path = models_dir() / f"{agent}.zip"
        if not path.is_file():
            raise AgentNotFound(
                f"the shipped {agent.upper()} agent {path} is missing: train one with `daslam train --reward {agent} "
                f"--map env1 --steps 6000000 --out runs/{agent}` and copy runs/{agent}/model.zip to {path} (and "
                f"runs/{agent}/config.yaml to {path.with_suffix('.yaml')}), or pass --agent PATH.zip")
        return path, reward or agent
    path = Path(agent)
    if path.suffix != ".zip":
        raise AgentNotFound(f"--agent {agent!r}: expected mc, ub or a PPO model .zip")
    if not path.is_file():
        raise AgentNotFound(f"--agent {agent}: no such file")
    if reward:
        return path, reward
    for side in (path.with_suffix(".yaml"), path.parent / "config.yaml", path.parent.parent / "config.yaml"):
        if side.is_file():
            import yaml

            kind = ((yaml.safe_load(side.read_text()) or {}).get("train") or {}).get("reward")
            if kind in ("mc", "ub"):
                return path, kind
    raise AgentNotFound(f"--agent {agent}: no config beside it says which reward it was trained with; pass "
                        "--reward mc|ub")


def load_policy(path: Path):
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    return PPO.load(path, device="cpu")


# --- one run -------------------------------------------------------------------------------------------------
def run_episode(env, policy, start_index: int, seed: int, full_coverage: float, deterministic: bool = True) -> dict:
    """One evaluation run on ``env`` (an :class:`ActiveSlamEnv` whose ``max_episode_steps`` is the budget)."""
    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed, options={"start_index": start_index})
    entropies, end = [], "budget"
    start_pose = info["start_pose"]
    while True:
        action, _ = policy.predict(obs, deterministic=deterministic)
        obs, _reward, terminated, truncated, info = env.step(int(action))
        entropies.append(info["entropy"])
        if terminated:
            end = "collision"
            break
        if info["completeness"] >= full_coverage:
            end = "coverage"
            break
        if truncated:
            break
    est, truth = env.trajectories()
    return {
        "seed": seed, "start_index": start_index, "start_pose": list(start_pose), "end": end,
        "collided": end == "collision", "steps": info["steps"], "time_s": info["sim_time_s"],
        "path_length_m": info["path_length_m"], "avg_entropy": float(np.mean(entropies)) if entropies else math.nan,
        "completeness": info["completeness"], "completeness_literal": info["completeness_literal"],
        "ate_m": metrics.ate(est[:, 1:3], truth[:, 1:3]), "final_d_opt": info["d_opt"],
        "loop_closures": info["loop_closures"], "keyframes": info["keyframes"],
        "wall_time_s": time.perf_counter() - t0,
    }


SUMMARY_KEYS = ("path_length_m", "time_s", "avg_entropy", "completeness", "completeness_literal", "ate_m")


def summarize(runs: list[dict]) -> dict:
    out: dict = {"runs": len(runs)}
    for k in SUMMARY_KEYS:
        v = np.array([r[k] for r in runs], dtype=np.float64)
        out[k] = float(np.nanmean(v)) if v.size else math.nan
        out[f"{k}_std"] = float(np.nanstd(v)) if v.size else math.nan
    out["collisions"] = int(sum(r["collided"] for r in runs))
    out["full_coverage"] = int(sum(r["end"] == "coverage" for r in runs))
    return out


# --- outputs -------------------------------------------------------------------------------------------------
def write_tum(path: Path, traj: np.ndarray) -> None:
    """TUM trajectory: ``t x y z qx qy qz qw`` per line (planar: z = 0, yaw as a quaternion about z)."""
    half = traj[:, 3] / 2.0
    rows = np.column_stack([traj[:, 0], traj[:, 1], traj[:, 2], np.zeros(len(traj)), np.zeros(len(traj)),
                            np.zeros(len(traj)), np.sin(half), np.cos(half)])
    np.savetxt(path, rows, fmt="%.6f", header="timestamp x y z qx qy qz qw", comments="# ")


def write_map(path: Path, grid: msg.Grid) -> Path:
    """The SLAM grid as a map_server YAML + PGM (occupied > 65%, free < 19.6%, else unknown, as map_saver)."""
    from daslam.maps import save_map

    cells = grid.cells_array()
    occupied = cells > 65
    unknown = (cells < 0) | ((cells >= 20) & ~occupied)
    i = grid.info
    return save_map(path, occupied, unknown, resolution_m=i.resolution_m, origin=(i.origin_x_m, i.origin_y_m, 0.0),
                    name=path.stem, description="final SLAM map of a daslam run")


def write_png(path: Path, grid: msg.Grid, est: np.ndarray, truth: np.ndarray, title: str = "") -> Path:
    """The SLAM map with the true (blue) and estimated (red) trajectories; start o, end x."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = grid.cells_array().astype(np.float64)
    img = np.where(cells < 0, 0.8, 1.0 - np.clip(cells, 0, 100) / 100.0)
    i = grid.info
    extent = (i.origin_x_m, i.origin_x_m + i.width * i.resolution_m, i.origin_y_m,
              i.origin_y_m + i.height * i.resolution_m)
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    ax.imshow(img, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent, interpolation="nearest")
    ax.plot(truth[:, 1], truth[:, 2], "-", color="tab:blue", lw=1.2, label="ground truth")
    ax.plot(est[:, 1], est[:, 2], "-", color="tab:red", lw=1.0, label="SLAM estimate")
    ax.plot(truth[0, 1], truth[0, 2], "o", color="k", ms=6, label="start")
    ax.plot(truth[-1, 1], truth[-1, 2], "x", color="k", ms=8, mew=2, label="end")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def save_run(env, run_dir: Path, title: str = "") -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    grid = env.grid()
    est, truth = env.trajectories()
    write_map(run_dir / "map.yaml", grid)
    write_tum(run_dir / "estimate.tum", est)
    write_tum(run_dir / "truth.tum", truth)
    write_png(run_dir / "map.png", grid, est, truth, title)


# --- daslam eval ---------------------------------------------------------------------------------------------
def evaluate(cfg: DaslamConfig, agent: str, map_name: str, runs: int | None = None, out: Path | None = None,
             json_out: Path | None = None, connect: str | None = None, reward: str | None = None,
             reuse_running: bool = True, in_process: bool = False, echo=print) -> dict:
    """``daslam eval``: ``runs`` runs of ``agent`` on ``map_name``; returns ``{"summary", "runs"}``.

    ``in_process`` runs the same sim and SLAM code in this process, with no router or services: the runs are
    identical (they depend on the seeds only) and faster, but there is nothing to ``--connect`` to
    or to record."""
    from daslam.inprocess import InProcessWorld
    from daslam.supervisor import worlds_for

    from .env import ActiveSlamEnv

    if in_process and (connect is not None or cfg.record.enabled):
        raise ValueError("--in-process runs without services: it cannot --connect to a router or --record them")
    ec = cfg.eval
    runs = runs or ec.runs
    model_path, kind = resolve_agent(agent, reward)  # fail before starting anything
    policy = load_policy(model_path)
    max_steps = int(math.ceil(ec.budget_s / cfg.sim.control_period_s))
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        write_resolved(cfg, out)
    results = []
    services_dir = out or Path("runs") / datetime.now().strftime("eval-%Y%m%d-%H%M%S")
    worlds_ctx = (contextlib.nullcontext((None, [cfg.world])) if in_process
                  else worlds_for(cfg, 1, connect, services_dir, reuse_running=reuse_running, echo=echo))
    with worlds_ctx as (endpoint, worlds):
        env = ActiveSlamEnv(router=endpoint, world=worlds[0], reward=kind, map=map_name, config=cfg,
                            max_episode_steps=max_steps, client=InProcessWorld(cfg) if in_process else None)
        try:
            if env.observation_space.shape != policy.observation_space.shape:
                raise ValueError(f"{model_path} expects observations of shape {policy.observation_space.shape}, "
                                 f"the env gives {env.observation_space.shape}")
            for i in range(runs):
                r = run_episode(env, policy, start_index=i, seed=ec.seed + i, full_coverage=ec.full_coverage,
                                deterministic=ec.deterministic)
                r["run"] = i
                results.append(r)
                echo(f"run {i}: {r['end']} after {r['time_s']:.1f} s, path {r['path_length_m']:.1f} m, "
                     f"completeness {100 * r['completeness']:.1f}%")
                if out is not None:
                    save_run(env, Path(out) / f"run-{i:02d}", f"{Path(agent).stem} on {map_name}, run {i}")
        finally:
            env.close()
    report = {"agent": str(model_path), "reward": kind, "map": map_name, "summary": summarize(results),
              "runs": results}
    if json_out is not None:
        Path(json_out).write_text(json.dumps(report, indent=2))
    if out is not None:
        (Path(out) / "eval.json").write_text(json.dumps(report, indent=2))
    return report


# --- daslam run (the main job) -------------------------------------------------------------------------------
def main_job(cfg: DaslamConfig, map_name: str = "env2", agent: str = "mc", seed: int = 0, out: Path | None = None,
             budget_s: float | None = None, echo=print) -> dict:
    """Start a router and a world, run the shipped MC agent once on ``map_name``, write the map with the trajectory
    as ``map.png`` (plus map_server map, TUM trajectories, ``eval.json``) into the run folder, stop everything.

    Returns the run's metrics (and ``png`` and ``run_dir``); raises :class:`AgentNotFound` if the model is missing."""
    run_dir = Path(out or Path("runs") / datetime.now().strftime("run-%Y%m%d-%H%M%S"))
    updates = {"eval": cfg.eval.model_copy(update={"seed": seed, **({"budget_s": budget_s} if budget_s else {})})}
    cfg = cfg.model_copy(update=updates)
    report = evaluate(cfg, agent, map_name, runs=1, out=run_dir, reuse_running=False, echo=echo)
    run = report["runs"][0]
    return {"map": map_name, "agent": report["agent"], **{k: v for k, v in run.items() if k != "start_pose"},
            "png": str(run_dir / "run-00" / "map.png"), "run_dir": str(run_dir)}
