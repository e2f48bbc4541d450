"""Pictures of runs: a map with trajectories and the last scan (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_run(path: Path, title: str, background: np.ndarray, extent: tuple[float, float, float, float],
             tracks: dict[str, np.ndarray], scan_xy: np.ndarray | None = None, robot=None) -> Path:
    """Write a PNG: ``background`` is an image with row 0 at the bottom (values 0 black .. 1 white) over ``extent``
    (x0, x1, y0, y1) in metres; ``tracks`` maps a label to an (N, 2) array of positions."""
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    ax.imshow(background, origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    for (label, xy), color in zip(tracks.items(), ("tab:blue", "tab:orange", "tab:green", "tab:purple")):
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.5, label=label)
    if scan_xy is not None and len(scan_xy):
        ax.scatter(scan_xy[:, 0], scan_xy[:, 1], s=3, color="tab:red", label="last scan")
    if robot is not None:
        x, y, th = robot
        ax.arrow(x, y, 0.25 * np.cos(th), 0.25 * np.sin(th), width=0.04, color="black", zorder=5)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def read_monitor(path: Path) -> dict[str, np.ndarray]:
    """The columns of an SB3 Monitor CSV (one JSON comment line, then a header)."""
    import csv

    with open(path) as f:
        f.readline()
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in (rows[0] if rows else {})}


def monitor_rewards(path: Path, max_steps: int | None = None) -> np.ndarray:
    """Episode rewards of a Monitor CSV, only the episodes that ended within ``max_steps`` env steps (a run that
    was resumed from its checkpoint at ``max_steps`` continues elsewhere)."""
    m = read_monitor(path)
    if not m:
        return np.zeros(0)
    keep = np.cumsum(m["l"]) <= max_steps if max_steps is not None else np.ones(len(m["r"]), bool)
    return m["r"][keep]


def plot_training(path: Path, runs: dict[str, list[tuple[Path, int | None]]], window: int = 50) -> Path:
    """The paper's Fig. 3: episode reward against episode number, one panel per agent; ``runs`` maps a label to the
    (Monitor CSV, steps it was resumed from or None) of its run and its resumed continuations, in order."""
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 3.6), dpi=100, squeeze=False)
    for ax, (label, files) in zip(axes[0], runs.items()):
        rewards = np.concatenate([monitor_rewards(f, cut) for f, cut in files]) if files else np.zeros(0)
        episodes = np.arange(1, len(rewards) + 1)
        ax.plot(episodes, rewards, lw=0.5, alpha=0.35, color="tab:blue", label="episode reward")
        if len(rewards) >= window:
            smooth = np.convolve(rewards, np.ones(window) / window, mode="valid")
            ax.plot(episodes[window - 1 :], smooth, color="tab:red", lw=1.5, label=f"mean of {window}")
        ax.set_xlabel("episode_number")
        ax.set_ylabel("episode_reward")
        ax.set_title(label)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
