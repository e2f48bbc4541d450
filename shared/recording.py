"""Recording with Rerun: one :class:`Recorder` per service and world, built from the config (docs/recording.md).

``open_recorder(cfg, service)`` returns a :class:`NullRecorder` when ``cfg.record.enabled`` is false (the default,
and what tests and CI get): its methods do nothing and ``rerun`` is not even imported, so a hot loop pays one
attribute check (``if rec.enabled:``). When on, it opens ``rr.RecordingStream(application_id="daslam",
recording_id=...)`` with the run's recording id (the same in every process of a run, so the viewer merges them)
and either saves to ``<run_dir>/<service>-<world>.rrd`` or streams to a running viewer (``record.connect_viewer``).

Time: every service calls :meth:`Recorder.set_time` with the (sim_time_s, seq, episode) of the frame it handles.
The recorder turns them into timelines that continue over the episodes of a run, identically in every process
(each sees the same last frame of every episode in lock-step): ``sim_time`` (duration, seconds), ``step`` (frames
since the run's first reset) and ``episode``. Entity paths come from :mod:`daslam.shared.entities`.

Close it from the main thread after the service loop (``try/finally``): that flushes and closes the file, so a
recording is complete after a normal stop and after SIGINT/SIGTERM (the services' signal handlers only stop the
loop). A process that dies by SIGKILL or ``os._exit`` loses what was not flushed yet.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import entities as ent

if TYPE_CHECKING:
    from .config import DaslamConfig, RecordConfig
    from .messages import GridInfo, ScanGeometry

log = logging.getLogger(__name__)

APPLICATION_ID = "daslam"

TRUTH_COLOR = (40, 180, 60)
ESTIMATE_COLOR = (230, 120, 20)
SCAN_COLOR = (220, 30, 30)
EDGE_COLOR = (90, 110, 200)
LOOP_COLOR = (230, 0, 200)
GOAL_COLOR = (250, 200, 0)
POSE_ARROW_M = 0.3


def recording_id(rec: "RecordConfig") -> str:
    """The run's recording id: ``record.recording_id``, else derived from the run folder (same in every process)."""
    if rec.recording_id:
        return rec.recording_id
    if rec.run_dir:
        return f"daslam-{Path(rec.run_dir).resolve().name}"
    raise ValueError("record.recording_id or record.run_dir must be set to record")


def enable(cfg: "DaslamConfig", run_dir: str | Path | None, connect_viewer: str | None = None,
           recording_id: str | None = None) -> "DaslamConfig":
    """A copy of ``cfg`` that records this run into ``run_dir`` (or streams to ``connect_viewer``).

    Call it in the parent before the run writes its config (``Launch`` writes it; services read it), so every process
    of the run shares the recording id. A fresh id is made unless one is given.
    """
    import uuid

    if run_dir is None and connect_viewer is None:
        raise ValueError("recording needs a run folder or a viewer address")
    name = Path(run_dir).name if run_dir is not None else "live"
    rid = recording_id or f"daslam-{name}-{uuid.uuid4().hex[:8]}"
    rec = cfg.record.model_copy(update={"enabled": True, "run_dir": str(run_dir) if run_dir is not None else None,
                                        "connect_viewer": connect_viewer, "recording_id": rid})
    return cfg.model_copy(update={"record": rec})


def default_run_dir(prefix: str = "run") -> Path:
    """``runs/<prefix>-<time>``: the default run folder of a recorded run."""
    from datetime import datetime

    return Path("runs") / datetime.now().strftime(f"{prefix}-%Y%m%d-%H%M%S")


def from_flags(cfg: "DaslamConfig", record: bool, connect_viewer: str | None,
               run_dir: str | Path | None) -> "DaslamConfig":
    """What ``--record`` / ``--connect-viewer`` mean for a command: ``cfg`` unchanged when neither is given, else
    recording enabled into ``run_dir`` (files) or to the viewer (stream). Call before the run writes its config."""
    if not (record or connect_viewer):
        return cfg
    return enable(cfg, run_dir, connect_viewer)


def open_recorder(cfg: "DaslamConfig", service: str, world: str | None = None) -> "Recorder | NullRecorder":
    """The recorder of ``service`` for ``world`` (default ``cfg.world``): a no-op unless ``cfg.record.enabled``."""
    if not cfg.record.enabled:
        return NullRecorder()
    return Recorder(cfg, service, world or cfg.world)


def scan_points(x: float, y: float, theta: float, ranges: np.ndarray, geometry: "ScanGeometry") -> np.ndarray:
    """(N, 2) map-frame hits of a scan taken at pose (x, y, theta); beams with no return (inf, NaN) are dropped."""
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(r)
    a = geometry.angle_min_rad + geometry.angle_increment_rad * np.flatnonzero(ok) + theta
    r = r[ok]
    return np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=1)


class _Trail:
    """A growing (N, 2) float array (amortised O(1) append, no list-to-array copy per log)."""

    def __init__(self):
        self._a = np.empty((256, 2))
        self.n = 0

    def append(self, x: float, y: float) -> None:
        if self.n == len(self._a):
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[self.n] = (x, y)
        self.n += 1

    def clear(self) -> None:
        self.n = 0

    def xy(self) -> np.ndarray:
        return self._a[: self.n]


def _xyz(xy: np.ndarray, z: float = 0.0) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float32).reshape(-1, 2)
    out = np.empty((len(xy), 3), dtype=np.float32)
    out[:, :2] = xy
    out[:, 2] = z
    return out


class _Column:
    """Per-frame rows of one entity waiting to be sent with ``send_columns`` (with their times)."""

    __slots__ = ("kind", "t", "step", "episode", "rows")

    def __init__(self, kind: str):
        self.kind = kind
        self.t: list[float] = []
        self.step: list[int] = []
        self.episode: list[int] = []
        self.rows: list[Any] = []


class NullRecorder:
    """Recording off: every method does nothing (the API of :class:`Recorder`)."""

    enabled = False

    def __bool__(self) -> bool:
        return False

    def set_time(self, sim_time_s: float, seq: int, episode: int = 0) -> None: ...
    def due(self, what: str) -> bool: return False
    def pose(self, kind: str, x: float, y: float, theta: float, trail: bool = True) -> None: ...
    def trajectory(self, kind: str, xy: np.ndarray) -> None: ...
    def scan(self, points_xy: np.ndarray) -> None: ...
    def grid(self, cells: np.ndarray, info: "GridInfo") -> None: ...
    def graph(self, nodes_xy: np.ndarray, edges: Iterable[tuple[int, int, bool]]) -> None: ...
    def goals(self, points_xy: np.ndarray | None) -> None: ...
    def scalar(self, name: str, value: float) -> None: ...
    def action(self, v: float | None = None, w: float | None = None, index: int | None = None) -> None: ...
    def reward(self, value: float) -> None: ...
    def event(self, text: str, level: str = "INFO") -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...

    def __enter__(self) -> "NullRecorder":
        return self

    def __exit__(self, *exc) -> None: ...


class Recorder:
    """Logs one service's data of one world to Rerun; see the module docstring. Not thread-safe: use one thread."""

    enabled = True

    def __init__(self, cfg: "DaslamConfig", service: str, world: str):
        import rerun as rr

        self.rr = rr
        self.cfg = cfg.record
        self.service, self.world = service, world
        self.period_s = float(cfg.sim.control_period_s)
        self.recording_id = recording_id(self.cfg)
        self.stream = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=self.recording_id)
        blueprint = default_blueprint([world])
        self.path: Path | None = None
        if self.cfg.connect_viewer:
            self.stream.connect_grpc(self.cfg.connect_viewer, default_blueprint=blueprint)
        else:
            if not self.cfg.run_dir:
                raise ValueError("record.run_dir must be set to record to files (or set record.connect_viewer)")
            self.path = Path(self.cfg.run_dir) / f"{service}-{world}.rrd"
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.stream.save(self.path, default_blueprint=blueprint)
        self.every = {"grid": self.cfg.grid_every_frames, "trajectory": self.cfg.trajectory_every_frames,
                      "graph": self.cfg.graph_every_frames, "scan": self.cfg.scan_every_frames}
        self._episode: int | None = None
        self._t_offset = 0.0
        self._step_offset = 0
        self._last_t = 0.0
        self._last_seq = 0
        self._frames = 0  # frames of this episode so far
        self._last_due = {k: -(10**9) for k in self.every}
        self._trail_dirty: set[str] = set()
        self._series: set[str] = set()
        self._styled: set[str] = set()
        self._closed = False
        self._columns: dict[str, _Column] = {}
        self._pending_frames = 0
        self._now = (0.0, 0, 0)
        self._traj = {ent.TRUTH: _Trail(), ent.ESTIMATE: _Trail()}
        self.logged = 0  # number of log calls (for cost figures)
        self.stream.log(ent.root(world), rr.TextLog(f"{service} of world {world} recording"), static=True)
        log.info("recording %s/%s to %s (recording id %s)", world, service, self.path or self.cfg.connect_viewer,
                 self.recording_id)

    # --- time ------------------------------------------------------------------------------------------------
    def set_time(self, sim_time_s: float, seq: int, episode: int = 0) -> None:
        """Set the time of what follows from a frame's (sim_time_s, seq, episode); see the module docstring."""
        if episode != self._episode:
            if self._episode is not None:
                self._flush_trails()
                self._t_offset += self._last_t + self.period_s
                self._step_offset += self._last_seq + 1
            self._episode = episode
            self._frames = 0
            self._last_due = {k: -(10**9) for k in self.every}
            for trail in self._traj.values():
                trail.clear()
        else:
            self._frames += 1
        self._last_t, self._last_seq = float(sim_time_s), int(seq)
        self._now = (self._t_offset + self._last_t, self._step_offset + self._last_seq, int(episode))
        self.stream.set_time(ent.SIM_TIME, duration=self._now[0])
        self.stream.set_time(ent.STEP, sequence=self._now[1])
        self.stream.set_time(ent.EPISODE, sequence=self._now[2])
        self._pending_frames += 1
        if self._pending_frames >= self.cfg.batch_frames:
            self._send_columns()

    @property
    def run_time_s(self) -> float:
        """The ``sim_time`` timeline's value now."""
        return self._t_offset + self._last_t

    @property
    def run_step(self) -> int:
        """The ``step`` timeline's value now."""
        return self._step_offset + self._last_seq

    def due(self, what: str) -> bool:
        """True (once) when ``what`` (grid, trajectory, graph, scan) is due by its rate limit; always on an
        episode's first frame. Call it before computing something costly only to log it."""
        if self._frames - self._last_due[what] >= self.every[what]:
            self._last_due[what] = self._frames
            return True
        return False

    def _log(self, path: str, *archetypes: Any, static: bool = False) -> None:
        self.stream.log(path, *archetypes, static=static)
        self.logged += 1

    def _push(self, path: str, kind: str, row: Any) -> None:
        col = self._columns.get(path)
        if col is None:
            col = self._columns[path] = _Column(kind)
        t, step, episode = self._now
        col.t.append(t)
        col.step.append(step)
        col.episode.append(episode)
        col.rows.append(row)

    def _send_columns(self) -> None:
        """Send every buffered per-frame row (poses, scans, series) as columns: one call per entity."""
        rr = self.rr
        self._pending_frames = 0
        for path, col in self._columns.items():
            n = len(col.rows)
            if n == 0:
                continue
            if col.kind == "scalar":
                columns = rr.Scalars.columns(scalars=np.asarray(col.rows, dtype=np.float64))
            elif col.kind == "pair":
                columns = rr.Scalars.columns(scalars=np.asarray(col.rows, dtype=np.float64).ravel()).partition(
                    np.full(n, 2))
            elif col.kind == "arrow":
                p = np.asarray(col.rows, dtype=np.float64)
                origins = np.column_stack([p[:, 0], p[:, 1], np.full(n, 0.02)]).astype(np.float32)
                vectors = np.column_stack([POSE_ARROW_M * np.cos(p[:, 2]), POSE_ARROW_M * np.sin(p[:, 2]),
                                           np.zeros(n)]).astype(np.float32)
                columns = rr.Arrows3D.columns(origins=origins, vectors=vectors)
            else:  # points
                lengths = np.fromiter((len(r) for r in col.rows), dtype=np.int64, count=n)
                pts = _xyz(np.concatenate(col.rows) if lengths.sum() else np.zeros((0, 2)), 0.03)
                columns = rr.Points3D.columns(positions=pts).partition(lengths)
            self.stream.send_columns(path, indexes=[
                rr.TimeColumn(ent.SIM_TIME, duration=np.asarray(col.t, dtype=np.float64)),
                rr.TimeColumn(ent.STEP, sequence=np.asarray(col.step, dtype=np.int64)),
                rr.TimeColumn(ent.EPISODE, sequence=np.asarray(col.episode, dtype=np.int64)),
            ], columns=columns)
            self.logged += 1
            col.t.clear()
            col.step.clear()
            col.episode.clear()
            col.rows.clear()

    def _style(self, path: str, archetype: Any, **fields: Any) -> None:
        """Log an entity's constant look (colors, radii) once, statically: per-step logs then carry only data
        (a third of the cost). Static components win over temporal ones, so these are never logged per step."""
        if path not in self._styled:
            self._styled.add(path)
            self._log(path, archetype.from_fields(**fields), static=True)

    # --- map view --------------------------------------------------------------------------------------------
    def pose(self, kind: str, x: float, y: float, theta: float, trail: bool = True) -> None:
        """The robot's pose (``entities.TRUTH`` or ``ESTIMATE``); with ``trail`` it extends the episode's
        trajectory, logged every ``trajectory_every_frames``."""
        path = ent.pose(self.world, kind)
        self._style(path, self.rr.Arrows3D, colors=[TRUTH_COLOR if kind == ent.TRUTH else ESTIMATE_COLOR],
                    radii=[0.03])
        self._push(path, "arrow", (x, y, theta))
        if trail:
            self._traj[kind].append(x, y)
            self._trail_dirty.add(kind)
            if self.due("trajectory"):
                self._flush_trails()

    def _flush_trails(self) -> None:
        for kind in sorted(self._trail_dirty):
            self.trajectory(kind, self._traj[kind].xy())
        self._trail_dirty.clear()

    def trajectory(self, kind: str, xy: np.ndarray) -> None:
        """The whole trajectory of the episode so far (replaces the last one: estimates move after a loop closure)."""
        rr = self.rr
        path = ent.trajectory(self.world, kind)
        self._style(path, rr.LineStrips3D, colors=[TRUTH_COLOR if kind == ent.TRUTH else ESTIMATE_COLOR],
                    radii=[0.015])
        self._log(path, rr.LineStrips3D.from_fields(strips=_xyz(xy, 0.01)[None]))

    def scan(self, points_xy: np.ndarray) -> None:
        """LiDAR hits in the map frame (see :func:`scan_points`)."""
        path = ent.scan(self.world)
        self._style(path, self.rr.Points3D, colors=[SCAN_COLOR], radii=[0.02])
        self._push(path, "points", np.asarray(points_xy, dtype=np.float64).reshape(-1, 2))

    def grid(self, cells: np.ndarray, info: "GridInfo") -> None:
        """Occupancy grid: int8 percent, -1 unknown, row 0 the bottom row (ROS OccupancyGrid conventions)."""
        rr = self.rr
        data = np.ascontiguousarray(cells, dtype=np.int8).view(np.uint8)
        self._log(ent.grid(self.world),
                  rr.GridMap(data=data.tobytes(),
                             format=rr.components.ImageFormat(width=info.width, height=info.height,
                                                              color_model="L", channel_datatype="U8"),
                             cell_size=info.resolution_m, translation=[info.origin_x_m, info.origin_y_m, -0.01],
                             colormap=rr.components.Colormap.RvizMap))

    def graph(self, nodes_xy: np.ndarray, edges: Iterable[tuple[int, int, bool]]) -> None:
        """Pose graph: nodes (keyframe positions) and edges ``(i, j, is_loop)``; loop closures drawn apart."""
        rr = self.rr
        nodes = _xyz(nodes_xy, 0.005)
        e = np.asarray(list(edges), dtype=np.int64).reshape(-1, 3)
        e = e[(e[:, :2] >= 0).all(axis=1) & (e[:, :2] < len(nodes)).all(axis=1)]
        odo = nodes[e[e[:, 2] == 0][:, :2]].reshape(-1, 2, 3)  # (E, 2, 3): the SDK's fast path for many strips
        loops = nodes[e[e[:, 2] != 0][:, :2]].reshape(-1, 2, 3)
        paths = ent.graph_nodes(self.world), ent.graph_edges(self.world), ent.graph_loops(self.world)
        self._style(paths[0], rr.Points3D, colors=[EDGE_COLOR], radii=[0.03])
        self._style(paths[1], rr.LineStrips3D, colors=[EDGE_COLOR], radii=[0.008])
        self._style(paths[2], rr.LineStrips3D, colors=[LOOP_COLOR], radii=[0.02])
        self._log(paths[0], rr.Points3D.from_fields(positions=nodes))
        self._log(paths[1], rr.LineStrips3D.from_fields(strips=odo))
        self._log(paths[2], rr.LineStrips3D.from_fields(strips=loops))

    def goals(self, points_xy: np.ndarray | None) -> None:
        """Goals of a planning agent (None or empty clears them)."""
        pts = np.zeros((0, 2)) if points_xy is None else np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        rr = self.rr
        path = ent.goal(self.world)
        self._style(path, rr.Points3D, colors=[GOAL_COLOR], radii=[0.08])
        self._log(path, rr.Points3D.from_fields(positions=_xyz(pts, 0.04)))

    # --- time series -----------------------------------------------------------------------------------------
    def scalar(self, name: str, value: float) -> None:
        """A metric as a time series under ``/<world>/metrics/<name>`` (non-finite values are skipped)."""
        self._series_value(ent.metric(self.world, name), name, value)

    def _series_value(self, path: str, name: str, value: float) -> None:
        value = float(value)
        if not math.isfinite(value):
            return
        if path not in self._series:
            self._series.add(path)
            self._log(path, self.rr.SeriesLines(names=name), static=True)
        self._push(path, "scalar", value)

    def action(self, v: float | None = None, w: float | None = None, index: int | None = None) -> None:
        """Commanded velocities and/or a discrete action index under ``/<world>/actions``."""
        if v is not None and w is not None:  # one entity, two series: one log call
            path = ent.action(self.world, ent.ACTION_VW)
            if path not in self._series:
                self._series.add(path)
                self._log(path, self.rr.SeriesLines(names=["v [m/s]", "w [rad/s]"]), static=True)
            self._push(path, "pair", (float(v), float(w)))
        elif v is not None:
            self._series_value(ent.action(self.world, ent.ACTION_V), "v [m/s]", v)
        elif w is not None:
            self._series_value(ent.action(self.world, ent.ACTION_W), "w [rad/s]", w)
        if index is not None:
            self._series_value(ent.action(self.world, ent.ACTION_INDEX), "action", index)

    def reward(self, value: float) -> None:
        self.scalar(ent.REWARD, value)

    def event(self, text: str, level: str = "INFO") -> None:
        """A text event (collision, reset, episode end) under ``/<world>/events``."""
        self._log(ent.events(self.world), self.rr.TextLog(text, level=level))

    # --- lifecycle -------------------------------------------------------------------------------------------
    def flush(self) -> None:
        """Send the buffered rows and wait until everything reached the file or viewer."""
        self._send_columns()
        self.stream.flush(timeout_sec=self.cfg.flush_timeout_s)

    def close(self) -> None:
        """Log what is pending, flush and close the sink; call from the main thread. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._episode is not None:
                self._flush_trails()
            self._send_columns()
            self.flush()
        except Exception as exc:  # a failing flush must not hide the service's own exit path
            log.warning("flushing the recording of %s/%s failed: %s", self.world, self.service, exc)
        finally:
            self.stream.disconnect()
        log.info("recording of %s/%s closed (%d log calls)", self.world, self.service, self.logged)

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def default_blueprint(worlds: list[str], view: dict[str, tuple[float, float, float]] | None = None):
    """The 2D map (grid, robots, scan, trajectories, graph, goals; seen from above) beside the metric plots, one tab
    per world. ``view`` maps a world to (centre x, centre y, extent m) of its map to aim the camera."""
    import rerun.blueprint as rrb

    def world_view(w: str):
        cx, cy, size = (view or {}).get(w, (0.0, 0.0, 12.0))
        eye = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=(cx, cy - 0.01, 1.2 * size),
                                look_target=(cx, cy, 0.0), eye_up=(0.0, 1.0, 0.0))
        return rrb.Horizontal(
            rrb.Spatial3DView(name=f"{w}: map", origin=ent.map_root(w), eye_controls=eye, line_grid=False),
            rrb.Vertical(
                rrb.TimeSeriesView(name=f"{w}: metrics", origin=ent.metrics_root(w)),
                rrb.TimeSeriesView(name=f"{w}: actions", origin=ent.actions_root(w)),
                rrb.TextLogView(name=f"{w}: events", origin=ent.events(w)),
                row_shares=[3, 2, 1],
            ),
            column_shares=[3, 2],
            name=w,
        )

    views = [world_view(w) for w in worlds] or [rrb.Spatial3DView(origin="/")]
    root = views[0] if len(views) == 1 else rrb.Tabs(*views)
    return rrb.Blueprint(root, collapse_panels=False)
