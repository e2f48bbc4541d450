"""Replay of a run's recordings: a headless summary, the viewer on all of them together, a rendered picture.

A recorded run folder holds one ``<service>-<world>.rrd`` per service (shared/recording.py). They share one
recording id, so the viewer merges them into one recording on one timeline. Everything here reads the files back
with the Rerun SDK (``rr.chunk.RrdReader(path).stream()``), never by looking at bytes.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from daslam.shared import entities as ent
from daslam.shared.recording import APPLICATION_ID, default_blueprint

TIMELINES = (ent.SIM_TIME, ent.STEP, ent.EPISODE)


def recordings(run_dir: str | Path) -> list[Path]:
    """The ``.rrd`` files of a run folder (sorted); raises FileNotFoundError naming the folder when there are none."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir} is not a folder")
    files = sorted(run_dir.glob("*.rrd"))
    if not files:
        raise FileNotFoundError(f"{run_dir} holds no .rrd recordings (was the run started with --record?)")
    return files


def _chunks(path: Path):
    import rerun as rr

    return rr.chunk.RrdReader(path).stream()


@dataclass
class EntityStats:
    rows: int = 0  # temporal rows (log calls at a time)
    static_rows: int = 0
    components: set[str] = field(default_factory=set)
    ranges: dict[str, list[float]] = field(default_factory=dict)  # timeline -> [min, max]

    def add_range(self, timeline: str, values: np.ndarray) -> None:
        if len(values) == 0:
            return
        lo, hi = float(values.min()), float(values.max())
        r = self.ranges.setdefault(timeline, [lo, hi])
        r[0], r[1] = min(r[0], lo), max(r[1], hi)


def _timeline_values(batch, name: str) -> np.ndarray | None:
    if name not in batch.schema.names:
        return None
    col = batch.column(name)
    values = col.cast("int64").to_numpy(zero_copy_only=False).astype(np.float64)
    return values / 1e9 if name == ent.SIM_TIME else values  # durations are stored in nanoseconds


def file_stats(path: str | Path) -> tuple[str | None, dict[str, EntityStats]]:
    """(recording id, per-entity statistics) of one ``.rrd`` file."""
    import rerun as rr

    reader = rr.chunk.RrdReader(path)
    recs = reader.recordings()
    rid = recs[0].recording_id if recs else None
    stats: dict[str, EntityStats] = defaultdict(EntityStats)
    for chunk in reader.stream():
        if chunk.entity_path.startswith("/__"):
            continue  # the SDK's own properties
        s = stats[chunk.entity_path]
        batch = chunk.to_record_batch()
        s.components.update(n.split(":", 1)[0] for n in batch.schema.names if ":" in n)
        if chunk.is_static:
            s.static_rows += chunk.num_rows
            continue
        s.rows += chunk.num_rows
        for tl in TIMELINES:
            values = _timeline_values(batch, tl)
            if values is not None:
                s.add_range(tl, values)
    return rid, dict(stats)


def summarize(run_dir: str | Path) -> dict[str, Any]:
    """What a run's recordings hold: per file its recording id and entities (rows, archetypes, time ranges)."""
    out: dict[str, Any] = {"run_dir": str(run_dir), "files": {}, "recording_ids": [], "time_range": {}}
    total: dict[str, list[float]] = {}
    for path in recordings(run_dir):
        rid, stats = file_stats(path)
        out["files"][path.name] = {
            "recording_id": rid,
            "bytes": path.stat().st_size,
            "entities": {
                e: {"rows": s.rows, "static_rows": s.static_rows, "archetypes": sorted(s.components),
                    "time_range": {k: tuple(v) for k, v in s.ranges.items()}}
                for e, s in sorted(stats.items())
            },
        }
        if rid not in out["recording_ids"]:
            out["recording_ids"].append(rid)
        for s in stats.values():
            for tl, (lo, hi) in s.ranges.items():
                r = total.setdefault(tl, [lo, hi])
                r[0], r[1] = min(r[0], lo), max(r[1], hi)
    out["time_range"] = {k: tuple(v) for k, v in total.items()}
    return out


def print_summary(summary: dict[str, Any], console=None) -> None:
    from rich.console import Console
    from rich.table import Table

    # piped or captured output gets a wide table (entity paths are long), a terminal its own width
    console = console or (Console() if sys.stdout.isatty() else Console(width=160))
    tr = summary["time_range"]
    head = f"recording id(s): {', '.join(map(str, summary['recording_ids']))}"
    if ent.SIM_TIME in tr:
        head += f"; sim_time {tr[ent.SIM_TIME][0]:.2f} .. {tr[ent.SIM_TIME][1]:.2f} s"
    if ent.STEP in tr:
        head += f"; step {int(tr[ent.STEP][0])} .. {int(tr[ent.STEP][1])}"
    if ent.EPISODE in tr:
        head += f"; episodes {int(tr[ent.EPISODE][0])} .. {int(tr[ent.EPISODE][1])}"
    console.print(f"[bold]{summary['run_dir']}[/]: {head}")
    for name, f in summary["files"].items():
        table = Table(title=f"{name} ({f['bytes'] / 1e6:.2f} MB)", title_justify="left")
        for col in ("entity", "archetypes", "rows"):
            table.add_column(col)
        table.add_column("sim_time [s]", justify="right")
        table.add_column("step", justify="right")
        for e, s in f["entities"].items():
            t = s["time_range"]
            st = f"{t[ent.SIM_TIME][0]:.2f} .. {t[ent.SIM_TIME][1]:.2f}" if ent.SIM_TIME in t else "static"
            sp = f"{int(t[ent.STEP][0])} .. {int(t[ent.STEP][1])}" if ent.STEP in t else ""
            table.add_row(e, ", ".join(s["archetypes"]), str(s["rows"]), st, sp)
        console.print(table)


# --- reading values back ---------------------------------------------------------------------------------------
def read(run_dir_or_file: str | Path, entity: str, component: str) -> tuple[np.ndarray, np.ndarray, list]:
    """(sim_time_s, step, values) of ``entity``'s temporal ``component`` (e.g. ``Points3D:positions``), sorted by
    step, over a run's files (or one file). Values are Python lists as Arrow gives them."""
    p = Path(run_dir_or_file)
    files = [p] if p.is_file() else recordings(p)
    times, steps, values = [], [], []
    for path in files:
        for chunk in _chunks(path):
            if chunk.entity_path != entity or chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            if component not in batch.schema.names:
                continue
            times.append(_timeline_values(batch, ent.SIM_TIME))
            steps.append(_timeline_values(batch, ent.STEP))
            values.extend(batch.column(component).to_pylist())
    if not times:
        return np.zeros(0), np.zeros(0), []
    t, s = np.concatenate(times), np.concatenate(steps)
    order = np.argsort(s, kind="stable")
    return t[order], s[order], [values[i] for i in order]


def latest(run_dir: str | Path, entity: str, component: str, at_step: float | None = None):
    """The last value of ``entity``'s ``component`` (at or before ``at_step``), or None."""
    _, steps, values = read(run_dir, entity, component)
    if at_step is not None:
        keep = np.flatnonzero(steps <= at_step)
        return values[keep[-1]] if len(keep) else None
    return values[-1] if values else None


def worlds(run_dir: str | Path) -> list[str]:
    """The worlds a run recorded (first part of the entity paths)."""
    found: set[str] = set()
    for path in recordings(run_dir):
        for chunk in _chunks(path):
            if not chunk.entity_path.startswith("/__"):
                found.add(ent.world_of(chunk.entity_path))
    return sorted(found)


def _grid_view(run_dir: Path, world: str) -> tuple[float, float, float] | None:
    fmt = latest(run_dir, ent.grid(world), "GridMap:format")
    cell = latest(run_dir, ent.grid(world), "GridMap:cell_size")
    tr = latest(run_dir, ent.grid(world), "GridMap:translation")
    if not (fmt and cell and tr):
        return None
    f = fmt[0] if isinstance(fmt, list) else fmt
    w, h = f["width"] * cell[0], f["height"] * cell[0]
    return tr[0][0] + w / 2, tr[0][1] + h / 2, max(w, h)


# --- viewer ----------------------------------------------------------------------------------------------------
def blueprint_file(run_dir: str | Path) -> Path:
    """Write ``replay.rbl``: the default blueprint for the run's worlds, the camera aimed at each world's grid."""
    run_dir = Path(run_dir)
    ws = worlds(run_dir)
    view = {w: v for w in ws if (v := _grid_view(run_dir, w)) is not None}
    out = run_dir / "replay.rbl"
    default_blueprint(ws, view).save(APPLICATION_ID, out)
    return out


def viewer_executable() -> list[str]:
    """The Rerun viewer/CLI shipped with rerun-sdk: its binary itself (the ``rerun`` script on PATH is a Python
    wrapper that runs it as a child, which a signal to the wrapper does not reach), else the wrapper."""
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).with_name("rerun")
        if binary.is_file():
            return [str(binary)]
    except ImportError:
        pass
    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return [str(beside)]
    found = shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun_cli"]


def viewer_command(run_dir: str | Path) -> list[str]:
    """The command that opens the Rerun viewer on every recording of the run together (and its blueprint)."""
    files = [str(p) for p in recordings(run_dir)]
    return [*viewer_executable(), *files, str(blueprint_file(run_dir))]


def open_viewer(run_dir: str | Path) -> int:
    """Open the viewer (blocks until it is closed); returns its exit code."""
    return subprocess.call(viewer_command(run_dir))


# --- a picture from the recorded data --------------------------------------------------------------------------
def _strip(run_dir: Path, entity: str) -> np.ndarray:
    v = latest(run_dir, entity, "LineStrips3D:strips")
    if not v:
        return np.zeros((0, 2))
    return np.asarray(v[0], dtype=np.float64).reshape(-1, 3)[:, :2]


def _strips(run_dir: Path, entity: str) -> list[np.ndarray]:
    v = latest(run_dir, entity, "LineStrips3D:strips")
    return [np.asarray(s, dtype=np.float64).reshape(-1, 3)[:, :2] for s in (v or [])]


def render(run_dir: str | Path, out: str | Path, world: str | None = None, dpi: int = 90) -> Path:
    """Render the end of a run from its recordings (read back with the SDK): the map view (grid, true and estimated
    trajectories, pose graph with loop closures, last scan) beside the metric plots. For docs; no viewer needed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    world = world or worlds(run_dir)[0]
    fig = plt.figure(figsize=(11, 5.2))
    gs = fig.add_gridspec(3, 2, width_ratios=[1.25, 1], hspace=0.55, wspace=0.18)
    ax = fig.add_subplot(gs[:, 0])

    data = latest(run_dir, ent.grid(world), "GridMap:data")
    if data:
        fmt = latest(run_dir, ent.grid(world), "GridMap:format")
        f = fmt[0] if isinstance(fmt, list) else fmt
        cell = latest(run_dir, ent.grid(world), "GridMap:cell_size")[0]
        tr = latest(run_dir, ent.grid(world), "GridMap:translation")[0]
        cells = np.frombuffer(bytes(data[0] if isinstance(data[0], (bytes, list)) else data), dtype=np.int8)
        cells = cells.reshape(f["height"], f["width"]).astype(np.float64)
        gray = np.clip(1.0 - cells / 100.0, 0.0, 1.0)
        rgb = np.repeat(gray[..., None], 3, axis=2)
        rgb[cells < 0] = (0.78, 0.82, 0.88)  # unknown
        extent = (tr[0], tr[0] + f["width"] * cell, tr[1], tr[1] + f["height"] * cell)
        ax.imshow(rgb, origin="lower", extent=extent, interpolation="nearest")
    for s in _strips(run_dir, ent.graph_edges(world)):
        ax.plot(s[:, 0], s[:, 1], color="#5a6ec8", lw=0.6, alpha=0.7)
    for k, s in enumerate(_strips(run_dir, ent.graph_loops(world))):
        ax.plot(s[:, 0], s[:, 1], color="#e600c8", lw=0.8, alpha=0.6, label="loop closures" if k == 0 else None)
    truth = _strip(run_dir, ent.trajectory(world, ent.TRUTH))
    est = _strip(run_dir, ent.trajectory(world, ent.ESTIMATE))
    if len(truth):
        ax.plot(truth[:, 0], truth[:, 1], color="#28b43c", lw=1.4, label="ground truth")
    if len(est):
        ax.plot(est[:, 0], est[:, 1], color="#e67814", lw=1.2, ls="--", label="SLAM estimate (keyframes)")
    scan = latest(run_dir, ent.scan(world), "Points3D:positions")
    if scan:
        pts = np.asarray(scan, dtype=np.float64).reshape(-1, 3)
        ax.scatter(pts[:, 0], pts[:, 1], s=2, color="#dc1e1e", label="last scan (map frame)")
    for kind, color in ((ent.TRUTH, "#28b43c"), (ent.ESTIMATE, "#e67814")):
        o = latest(run_dir, ent.pose(world, kind), "Arrows3D:origins")
        v = latest(run_dir, ent.pose(world, kind), "Arrows3D:vectors")
        if o and v:
            ax.arrow(o[0][0], o[0][1], v[0][0], v[0][1], width=0.04, color=color, length_includes_head=True)
    known = [p for p in (truth, est) if len(p)]
    if data:  # frame the mapped part of the grid
        rows, cols = np.nonzero(cells >= 0)
        if len(rows):
            known.append(np.column_stack([tr[0] + (cols + 0.5) * cell, tr[1] + (rows + 0.5) * cell]))
    if known:
        pts = np.vstack(known)
        lo, hi = pts.min(axis=0) - 0.3, pts.max(axis=0) + 0.3
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    ax.set_title(f"{world}: map view", fontsize=10)

    series = [(ent.COMPLETENESS, "completeness"), (ent.ENTROPY, "entropy"), (ent.D_OPT, "D-optimality")]
    for row, (name, label) in enumerate(series):
        a = fig.add_subplot(gs[row, 1])
        t, _, vals = read(run_dir, ent.metric(world, name), "Scalars:scalars")
        if len(t):
            a.plot(t, [v[0] for v in vals], lw=1.2)
        a.set_title(label, fontsize=9)
        a.tick_params(labelsize=7)
        if row == len(series) - 1:
            a.set_xlabel("sim_time [s]", fontsize=8)
    fig.suptitle(f"daslam replay of {run_dir.name} (rendered from the .rrd recordings)", fontsize=10)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out
