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
