"""Run the SLAM over a ROS 1 bag (``/scan`` + ``/odom``) and score it with the relation metric of Kümmerle et al.

``run_slam_eval`` is what ``daslam slam-eval`` calls; ``python -m daslam.slam.offline BAG --relations FILE`` works
too.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from daslam.shared import metrics
from daslam.shared.config import SlamConfig
from daslam.shared.messages import ScanGeometry
from daslam.slam import se2
from daslam.slam.core import Slam


def _stamp(h) -> float:
    return h.stamp.sec + h.stamp.nanosec * 1e-9


def read_bag(bag: Path, scan_topic: str = "/scan", odom_topic: str = "/odom", t_max_s: float | None = None):
    """Scans (stamps, ranges list, geometry per scan) and odometry (stamps, (N, 3) poses) from a ROS 1/2 bag."""
    from rosbags.highlevel import AnyReader

    scans_t, scans_r, geoms = [], [], []
    odom_t, odom_p = [], []
    with AnyReader([Path(bag)]) as reader:
        conns = [c for c in reader.connections if c.topic in (scan_topic, odom_topic)]
        if not any(c.topic == scan_topic for c in conns) or not any(c.topic == odom_topic for c in conns):
            raise ValueError(f"{bag}: needs {scan_topic} and {odom_topic}; has {[c.topic for c in reader.connections]}")
        t0 = None
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            ts = _stamp(msg.header)
            if t0 is None:
                t0 = ts
            if t_max_s is not None and ts - t0 > t_max_s:
                break
            if conn.topic == scan_topic:
                scans_t.append(ts)
                scans_r.append(np.asarray(msg.ranges, dtype=np.float32))
                geoms.append((float(msg.angle_min), float(msg.angle_increment), float(msg.range_min),
                              float(msg.range_max), len(msg.ranges)))  # fmt: skip
            else:
                q = msg.pose.pose.orientation
                p = msg.pose.pose.position
                odom_t.append(ts)
                odom_p.append((p.x, p.y, se2.yaw_from_quat(q.x, q.y, q.z, q.w)))
    ot = np.asarray(odom_t)
    op = np.asarray(odom_p).reshape(-1, 3)
    order = np.argsort(ot, kind="stable")
    return np.asarray(scans_t), scans_r, geoms, ot[order], op[order]


def interpolate_odom(ot: np.ndarray, op: np.ndarray, t: float) -> tuple[float, float, float]:
    """Odometry pose at ``t`` (linear between the bracketing messages, held at the ends)."""
    i = int(np.searchsorted(ot, t))
    if i <= 0:
        return tuple(map(float, op[0]))
    if i >= ot.size:
        return tuple(map(float, op[-1]))
    t0, t1 = ot[i - 1], ot[i]
    f = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
    return se2.interpolate(tuple(op[i - 1]), tuple(op[i]), float(f))


def write_tum(path: Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    with open(path, "w") as fh:
        for t, (x, y, th) in zip(stamps, poses):
            qx, qy, qz, qw = se2.quat_z(float(th))
            fh.write(f"{t:.6f} {x:.6f} {y:.6f} 0.000000 {qx:.6f} {qy:.6f} {qz:.9f} {qw:.9f}\n")


def write_map_png(path: Path, slam: Slam, poses: np.ndarray, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    cells = slam.grid_cells()
    info = slam.grid_info()
    known = cells >= 0
    if known.any():  # crop to the known area
        rows, cols = np.flatnonzero(known.any(axis=1)), np.flatnonzero(known.any(axis=0))
        r0, r1, c0, c1 = max(rows[0] - 10, 0), rows[-1] + 11, max(cols[0] - 10, 0), cols[-1] + 11
    else:
        r0, r1, c0, c1 = 0, cells.shape[0], 0, cells.shape[1]
    sub = cells[r0:r1, c0:c1]
    img = np.full(sub.shape, 205, dtype=np.uint8)
    k = sub >= 0
    img[k] = (255 - sub[k].astype(np.int32) * 255 // 100).astype(np.uint8)
    res = info.resolution_m
    ext = (info.origin_x_m + c0 * res, info.origin_x_m + c1 * res, info.origin_y_m + r0 * res,
           info.origin_y_m + r1 * res)  # fmt: skip
    h, w = sub.shape
    scale = min(1.0, 1000.0 / max(h, w))
    fig = plt.figure(figsize=(w * scale / 100 + 0.4, h * scale / 100 + 0.6), dpi=100)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.92))
    ax.imshow(img, cmap="gray", vmin=0, vmax=255, origin="lower", extent=ext, interpolation="nearest")
    ax.plot(poses[:, 0], poses[:, 1], "-", color="tab:red", lw=0.6, alpha=0.8)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=8)
    tmp = Path(path).with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    Image.open(tmp).convert("RGB").quantize(colors=32).save(path, optimize=True)
    tmp.unlink()


def run_slam_eval(
    bag: Path,
    relations: Path | None,
    cfg: SlamConfig | None = None,
    json_out: Path | None = None,
    map_png: Path | None = None,
    trajectory_tum: Path | None = None,
    progress: bool = True,
    t_max_s: float | None = None,
) -> dict:
    """Run :class:`Slam` over ``bag`` and score it against ``relations`` (Kümmerle et al. 2009).

    ``t_max_s`` limits the run to the first seconds of the log (relations inside that window are scored, the
    others are reported in ``relations_outside_window``).
    """
    cfg = cfg or SlamConfig()
    bag = Path(bag)
    t_read = time.perf_counter()
    st, ranges, geoms, ot, op = read_bag(bag, t_max_s=t_max_s)
    read_s = time.perf_counter() - t_read
    if st.size == 0:
        raise ValueError(f"{bag}: no scans")
    slam = Slam(cfg)
    slam.reset(interpolate_odom(ot, op, float(st[0])))
    geo_cache: dict[tuple, ScanGeometry] = {}
    per_scan_ms = np.zeros(st.size)
    it = range(st.size)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"slam {bag.name}", unit="scan", mininterval=1.0)
    t_run = time.perf_counter()
    statuses: dict[str, int] = {}
    for n in it:
        g = geoms[n]
        geo = geo_cache.get(g)
        if geo is None:
            geo = geo_cache[g] = ScanGeometry(*g)
        odom = interpolate_odom(ot, op, float(st[n]))
        t0 = time.perf_counter()
        est = slam.process(ranges[n], geo, odom, float(st[n]))
        per_scan_ms[n] = (time.perf_counter() - t0) * 1e3
        if est.status != "ok":
            key = est.status.split(":")[0].split("(")[0].strip()[:40]
            statuses[key] = statuses.get(key, 0) + 1
        if progress and n % 200 == 0:
            it.set_postfix(kf=est.keyframes, loops=est.loop_closures, refresh=False)
    t_fin = time.perf_counter()
    slam.finalize()
    finalize_s = time.perf_counter() - t_fin
    runtime = time.perf_counter() - t_run
    stamps, poses = slam.scan_trajectory()
    duration = float(st[-1] - st[0])
    out: dict = {
        "bag": str(bag),
        "scans": int(st.size),
        "keyframes": int(slam.n_kf),
        "loop_closures": int(slam.loop_closures),
        "runtime_s": runtime,
        "read_s": read_s,
        "finalize_s": finalize_s,
        "data_duration_s": duration,
        "realtime_factor": duration / runtime if runtime > 0 else math.inf,
        "per_scan_ms_p50": float(np.percentile(per_scan_ms, 50)),
        "per_scan_ms_p99": float(np.percentile(per_scan_ms, 99)),
        "per_scan_ms_max": float(per_scan_ms.max()),
        "rejected_frames": int(slam.rejected_frames),
        "rejected": dict(slam.rejected),
        "statuses": statuses,
        "graph_rebuilds": int(slam.graph.rebuilds),
        "graph_refused_factors": int(slam.graph.refused),
    }
    if relations is not None:
        rel = metrics.load_relations(relations)
        inside = rel[(rel[:, 0] <= st[-1] + 1e-3) & (rel[:, 1] <= st[-1] + 1e-3)]
        out["relations_outside_window"] = int(rel.shape[0] - inside.shape[0])
        errs = metrics.relation_errors((stamps, poses), inside)
        out.update(errs.summary())
    out["config"] = cfg.model_dump(mode="json")
    if trajectory_tum is not None:
        write_tum(Path(trajectory_tum), stamps, poses)
    if map_png is not None:
        title = f"{bag.name}: {slam.n_kf} keyframes, {slam.loop_closures} loop closures"
        if "trans_err_mean_m" in out:
            title += f", relation error {out['trans_err_mean_m']:.4f} m / {out['rot_err_mean_deg']:.2f} deg"
        write_map_png(Path(map_png), slam, poses, title)
    if json_out is not None:
        Path(json_out).write_text(json.dumps(out, indent=2))
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("bag", type=Path)
    ap.add_argument("--relations", type=Path)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--map-png", type=Path)
    ap.add_argument("--trajectory", type=Path)
    ap.add_argument("--t-max", type=float, default=None, help="only the first seconds of the log")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    out = run_slam_eval(a.bag, a.relations, SlamConfig(), a.json, a.map_png, a.trajectory, not a.no_progress, a.t_max)
    print(json.dumps({k: v for k, v in out.items() if k != "config"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
