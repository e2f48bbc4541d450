"""The SLAM itself, free of any transport: one :meth:`Slam.process` call per scan (see docs/slam.md).

Front end: every scan is matched (correlative search + Gauss-Newton) against a likelihood field of the last
``local_map_keyframes`` keyframes, starting from the odometry prediction. Keyframes (moved or turned enough) go into
an iSAM2 pose graph with an odometry factor and a scan-matching factor to the previous keyframe; loop closures are
searched against older keyframes that are near in space and far along the graph, verified, and added with a
Cauchy kernel. The occupancy grid integrates keyframes and is re-rendered from them after a loop closure (deferred
by scan count). Every scan gets a pose: the last keyframe's estimate composed with the scan's matched (or odometry)
offset from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from daslam.shared import metrics
from daslam.shared.config import SlamConfig
from daslam.shared.messages import GridInfo, ScanGeometry
from daslam.slam import se2
from daslam.slam.graph import PoseGraph
from daslam.slam.grid import OccupancyGrid
from daslam.slam.scan_matcher import LikelihoodField, MatchResult, match, scan_to_points


@dataclass
class SlamEstimate:
    """SLAM output after one scan. ``cov`` is the 3x3 covariance of (x, y, theta) in world axes."""

    stamp_s: float
    pose: tuple[float, float, float]
    cov: np.ndarray
    d_opt: float
    entropy: float
    keyframes: int
    loop_closures: int
    rejected: int  # frames rejected so far (bad input)
    status: str = "ok"
    is_keyframe: bool = False
    loop_closed: bool = False
    match_score: float = math.nan
    rejected_detail: dict = field(default_factory=dict)


@dataclass
class _Submap:
    """Likelihood field of some keyframes in the frame of keyframe ``anchor``: a rigid correction of the whole
    submap leaves it valid; it is rebuilt when a member's pose relative to the anchor moved (``rel``: the relative
    poses the points were splatted at)."""

    anchor: int
    members: list[int]
    rel: np.ndarray  # (len(members), 3)
    field: LikelihoodField | None


def _to_world(res: MatchResult, anchor: se2.Pose) -> MatchResult:
    """A match made in the frame of the pose ``anchor``, expressed in world axes."""
    rot = lambda m: se2.rotate_cov(m, anchor[2])  # noqa: E731
    return MatchResult(pose=se2.compose(anchor, res.pose), score=res.score, search_score=res.search_score,
                       cov=rot(res.cov), hessian=rot(res.hessian), n_points=res.n_points,
                       refine_shift_m=res.refine_shift_m)  # fmt: skip


REJECT_KINDS = ("beam_count", "bad_odometry", "bad_stamp", "out_of_order", "odom_jump", "invalid_beams", "few_points")


class Slam:
    def __init__(self, cfg: SlamConfig | None = None):
        self.cfg = cfg or SlamConfig()
        self.reset((0.0, 0.0, 0.0))

    # --- lifecycle -----------------------------------------------------------------------------------------
    def reset(
        self,
        start_pose: tuple[float, float, float],
        grid: GridInfo | None = None,
        observable: np.ndarray | None = None,
    ) -> None:
        """Drop graph and grid; the next scan becomes keyframe 0 at ``start_pose``."""
        c = self.cfg
        if not all(math.isfinite(v) for v in start_pose):
            raise ValueError(f"start pose {start_pose} is not finite")
        self.start_pose = (float(start_pose[0]), float(start_pose[1]), float(se2.wrap(start_pose[2])))
        self.graph = PoseGraph(c.isam_relinearize_threshold, c.isam_relinearize_skip)
        self.grid = OccupancyGrid(
            c.grid_resolution_m, info=grid, center=self.start_pose[:2], initial_half_size_m=c.grid_initial_half_size_m,
            margin_m=c.grid_margin_m, l_hit=c.grid_logodds_hit, l_miss=c.grid_logodds_miss,
            l_min=c.grid_logodds_min, l_max=c.grid_logodds_max,
        )  # fmt: skip
        if observable is not None:
            observable = np.asarray(observable, dtype=bool)
            if grid is None or observable.shape != (grid.height, grid.width):
                raise ValueError(
                    f"observable mask {observable.shape} does not fit the grid "
                    f"{None if grid is None else (grid.height, grid.width)}"
                )
        self.observable = observable
        self._completeness = None if observable is None else metrics.CompletenessMeter(observable)
        self.n_kf = 0
        self._kf_pts: list[np.ndarray] = []  # hits, sensor frame (float32)
        self._kf_free: list[np.ndarray] = []  # free end points of no-return beams, sensor frame
        self._kf_xyt = np.zeros((256, 3))  # current estimates
        self._kf_drawn = np.zeros((256, 3))  # the poses the live grid integrated them at
        self._kf_odom: list[se2.Pose] = []  # odometry chain at each keyframe
        self._scan_stamps: list[float] = []
        self._scan_kf: list[int] = []
        self._scan_rel: list[se2.Pose] = []
        self.loop_closures = 0
        self.loops: list[tuple[int, int]] = []
        self._last_loop_kf = 0
        self.rejected = {k: 0 for k in REJECT_KINDS}
        self.rejected_frames = 0
        self.scans = 0  # accepted scans
        self._last_stamp = -math.inf
        self._last_odom: se2.Pose | None = None
        self._odom_chain: se2.Pose = (0.0, 0.0, 0.0)
        self.pose = self.start_pose
        self._rel: se2.Pose = (0.0, 0.0, 0.0)  # current pose relative to the last keyframe's estimate
        self._rel_path = [0.0, 0.0]  # distance and rotation travelled since the last keyframe
        self._kf_cov_body = np.diag([c.prior_sd_xy_m**2, c.prior_sd_xy_m**2, c.prior_sd_theta_rad**2])
        self.cov = se2.rotate_cov(self._kf_cov_body, self.start_pose[2])
        self._local: list[_Submap] = []  # local submaps, oldest first; scans match the oldest
        self._loop_cache: dict[int, _Submap] = {}  # candidate submaps by anchor, least recently used first
        self.submap_builds = 0  # fields built from scratch (local rebuilds and loop submaps), for profiling
        self.loop_searches = 0
        self._shadow: OccupancyGrid | None = None  # grid being re-rendered in chunks
        self._shadow_next = 0
        self._rerender_at: int | None = None
        self._last_rerender = -(10**9)
        self._graph_status = ""
        self._last = None

    # --- per scan ------------------------------------------------------------------------------------------
    def process(
        self, ranges: np.ndarray, geometry: ScanGeometry, odom: tuple[float, float, float], stamp_s: float
    ) -> SlamEstimate:
        c = self.cfg
        issues: list[str] = []
        ranges = np.asarray(ranges).ravel()
        # --- frame-level validation: a rejected frame changes nothing
        reason = None
        if ranges.size != int(geometry.beams) or geometry.beams <= 0:
            reason = ("beam_count", f"{ranges.size} ranges for {geometry.beams} declared beams")
        elif not all(math.isfinite(float(v)) for v in odom):
            reason = ("bad_odometry", f"odometry {tuple(odom)} not finite")
        elif not math.isfinite(float(stamp_s)):
            reason = ("bad_stamp", f"stamp {stamp_s} not finite")
        elif stamp_s <= self._last_stamp:
            reason = ("out_of_order", f"stamp {stamp_s:.6f} not after {self._last_stamp:.6f}")
        if reason is not None:
            self.rejected[reason[0]] += 1
            self.rejected_frames += 1
            return self._estimate(float(stamp_s) if math.isfinite(float(stamp_s)) else self._last_stamp,
                                  f"rejected frame: {reason[1]}", False, False, math.nan)  # fmt: skip
        stamp_s = float(stamp_s)
        odom = (float(odom[0]), float(odom[1]), float(odom[2]))
        self._last_stamp = stamp_s
        if self._last_odom is None:
            self._prev_stamp = stamp_s
        self.scans += 1
        angles = geometry.angles()
        pts, no_ret, n_invalid = scan_to_points(
            ranges, angles, geometry.range_min_m, geometry.range_max_m, c.scan_max_range_m
        )
        if n_invalid:  # NaN, negative or below range_min: ignored and counted (normal for a real laser, no status)
            self.rejected["invalid_beams"] += n_invalid
        free_r = min(c.no_return_free_range_m, geometry.range_max_m)
        frees = (
            np.column_stack((free_r * np.cos(no_ret), free_r * np.sin(no_ret)))
            if free_r > 0 and no_ret.size
            else np.zeros((0, 2))
        )

        # --- first scan: keyframe 0 at the start pose
        if self._last_odom is None:
            self._last_odom = odom
            self._start_keyframe(pts, frees, stamp_s)
            self._record_scan(stamp_s, 0, (0.0, 0.0, 0.0))
            return self._estimate(stamp_s, "; ".join(issues) or "ok", True, False, math.nan)

        # --- odometry prediction
        delta = se2.between(self._last_odom, odom)
        self._last_odom = odom
        dt = stamp_s - self._prev_stamp
        self._prev_stamp = stamp_s
        if (math.hypot(delta[0], delta[1]) > c.odom_jump_m + c.odom_max_speed_mps * dt
                or abs(delta[2]) > c.odom_jump_rad + c.odom_max_turn_radps * dt):  # fmt: skip
            self.rejected["odom_jump"] += 1
            issues.append(f"odometry jump ({math.hypot(delta[0], delta[1]):.2f} m, {delta[2]:.2f} rad) re-anchored")
            delta = (0.0, 0.0, 0.0)
        self._odom_chain = se2.compose(self._odom_chain, delta)
        self._rel_path[0] += math.hypot(delta[0], delta[1])
        self._rel_path[1] += abs(delta[2])
        predicted = se2.compose(self.pose, delta)

        # --- scan to local map
        res: MatchResult | None = None
        mpts = self._match_points(pts)
        pose = predicted
        if mpts.shape[0] < c.min_points:
            self.rejected["few_points"] += 1
            issues.append(f"only {mpts.shape[0]} hits: odometry only")
        elif self._local:
            sm = self._local[0]
            apose = self._pose(sm.anchor)
            fld = self._local_field(sm)
            prior = se2.between(apose, predicted)
            res = match(
                fld, mpts, prior, c.match_window_xy_m, c.match_window_theta_rad, c.match_step_theta_rad,
                max_levels=1, cov_scale=c.match_cov_scale, sd_floor_xy_m=c.match_sd_floor_xy_m,
                sd_floor_theta_rad=c.match_sd_floor_theta_rad, sd_max_xy_m=c.match_sd_max_xy_m,
                sd_max_theta_rad=c.match_sd_max_theta_rad,
            )  # fmt: skip
            recover = c.match_recovery_window_xy_m > 0 or c.match_recovery_window_theta_rad > 0
            if res.score < c.match_min_score and recover:
                res2 = match(
                    fld, mpts, prior, c.match_recovery_window_xy_m, c.match_recovery_window_theta_rad,
                    c.match_step_theta_rad, max_levels=3, cov_scale=c.match_cov_scale,
                    sd_floor_xy_m=c.match_sd_floor_xy_m,
                    sd_floor_theta_rad=c.match_sd_floor_theta_rad, sd_max_xy_m=c.match_sd_max_xy_m,
                    sd_max_theta_rad=c.match_sd_max_theta_rad,
                )  # fmt: skip
                if res2.score >= c.match_min_score:
                    issues.append(f"scan match recovered by a wide search ({res.score:.2f} -> {res2.score:.2f})")
                    res = res2
            if res.score >= c.match_min_score:
                res = _to_world(res, apose)
                pose = res.pose
            else:
                issues.append(f"scan match weak ({res.score:.2f}): odometry only")
                res = None
        kf_pose = self._kf_xyt[self.n_kf - 1]
        kf_pose = (float(kf_pose[0]), float(kf_pose[1]), float(kf_pose[2]))
        rel = se2.between(kf_pose, pose)
        is_kf = math.hypot(rel[0], rel[1]) >= c.keyframe_distance_m or abs(rel[2]) >= c.keyframe_angle_rad
        loop_closed = False
        if is_kf:
            loop_closed = self._add_keyframe(pose, rel, res, pts, frees, stamp_s)
            if self._graph_status:
                issues.append(self._graph_status)
            self._record_scan(stamp_s, self.n_kf - 1, (0.0, 0.0, 0.0))
        else:
            self._rel = rel
            self.pose = pose
            self._update_cov_between()
            self._record_scan(stamp_s, self.n_kf - 1, rel)
        self._deferred()
        return self._estimate(stamp_s, "; ".join(issues) or "ok", is_kf, loop_closed,
                              res.score if res is not None else math.nan)  # fmt: skip

    def _pose(self, i: int) -> se2.Pose:
        p = self._kf_xyt[i]
        return (float(p[0]), float(p[1]), float(p[2]))

    def _match_points(self, pts: np.ndarray) -> np.ndarray:
        lim = self.cfg.local_map_radius_m - 2.0
        if pts.shape[0] == 0:
            return pts
        return pts[(pts[:, 0] ** 2 + pts[:, 1] ** 2) < lim * lim]

    def _record_scan(self, stamp: float, kf: int, rel: se2.Pose) -> None:
        self._scan_stamps.append(stamp)
        self._scan_kf.append(kf)
        self._scan_rel.append(rel)

    def _estimate(self, stamp, status, is_kf, loop_closed, score) -> SlamEstimate:
        cov = self.cov
        return SlamEstimate(
            stamp_s=stamp,
            pose=tuple(map(float, self.pose)),
            cov=cov.copy(),
            d_opt=metrics.d_optimality(cov),
            entropy=metrics.pose_entropy(cov),
            keyframes=self.n_kf,
            loop_closures=self.loop_closures,
            rejected=self.rejected_frames,
            status=status,
            is_keyframe=is_kf,
            loop_closed=loop_closed,
            match_score=score,
            rejected_detail=dict(self.rejected),
        )

    # --- covariance helpers --------------------------------------------------------------------------------
    def _odom_cov(self, dist: float, rot: float, floor: bool = True) -> np.ndarray:
        c = self.cfg
        sxy = (c.odom_sd_floor_xy_m if floor else 0.0) + c.odom_sd_xy_per_m * dist
        sth = (c.odom_sd_floor_theta_rad if floor else 0.0) + c.odom_sd_theta_per_rad * rot
        sth += c.odom_sd_theta_per_m * dist
        return np.diag([sxy * sxy, sxy * sxy, sth * sth])

    def _update_cov_between(self) -> None:
        """Keyframe marginal carried to the current pose plus the odometry growth since the keyframe (the
        proportional terms only: the per-factor floors would make the first scan after a keyframe jump)."""
        a = se2.adjoint(se2.inverse(self._rel))
        body = a @ self._kf_cov_body @ a.T + self._odom_cov(*self._rel_path, floor=False)
        self.cov = se2.rotate_cov(body, self.pose[2])

    # --- keyframes -----------------------------------------------------------------------------------------
    def _store_keyframe(self, pose: se2.Pose, pts: np.ndarray, frees: np.ndarray) -> int:
        k = self.n_kf
        if k >= self._kf_xyt.shape[0]:
            self._kf_xyt = np.vstack((self._kf_xyt, np.zeros_like(self._kf_xyt)))
            self._kf_drawn = np.vstack((self._kf_drawn, np.zeros_like(self._kf_drawn)))
        self._kf_xyt[k] = pose
        self._kf_pts.append(np.asarray(pts, dtype=np.float32))
        self._kf_free.append(np.asarray(frees, dtype=np.float32))
        self._kf_odom.append(self._odom_chain)
        self.n_kf = k + 1
        return k

    def _start_keyframe(self, pts, frees, stamp) -> None:
        c = self.cfg
        k = self._store_keyframe(self.start_pose, pts, frees)
        self.graph.add_pose(k, self.start_pose)
        prior = np.diag([c.prior_sd_xy_m**2, c.prior_sd_xy_m**2, c.prior_sd_theta_rad**2])
        self.graph.add_prior(k, self.start_pose, prior)
        self._graph_status = self.graph.update()
        self._after_graph_update(k, full=False)
        self._update_local_map(k)
        self._draw(k)

    def _add_keyframe(self, pose, rel, res: MatchResult | None, pts, frees, stamp) -> bool:
        c = self.cfg
        prev = self.n_kf - 1
        k = self._store_keyframe(pose, pts, frees)
        self._graph_status = ""
        self.graph.add_pose(k, pose)
        z_odom = se2.between(self._kf_odom[prev], self._kf_odom[k])
        self.graph.add_between("odom", prev, k, z_odom, self._odom_cov(*self._rel_path))
        if res is not None:
            # the match fixes pose k in world axes against a map anchored on the recent keyframes: as a relative
            # measurement from the previous keyframe its covariance lives in the body frame of k
            self.graph.add_between("match", prev, k, rel, se2.rotate_cov(res.cov, -pose[2]))
        status = self.graph.update()
        loop_closed = False
        cooling = self.loop_closures > 0 and k - self._last_loop_kf < c.loop_cooldown_keyframes
        if self.cfg.loop_max_candidates > 0 and k % c.loop_every_keyframes == 0 and not cooling:
            self._kf_xyt[k] = self.graph.estimate(k)
            loop_closed = self._search_loops(k)
            if loop_closed:
                s2 = self.graph.update(extra_iterations=c.loop_extra_updates)
                status = "; ".join(x for x in (status, s2) if x)
        self._graph_status = status
        self._after_graph_update(k, full=loop_closed or bool(status) or k % 100 == 0)
        if loop_closed and self._grid_moved():
            if self._rerender_at is None:
                self._rerender_at = max(self.scans + c.grid_rerender_delay_scans,
                                        self._last_rerender + c.grid_rerender_min_interval_scans)  # fmt: skip
        self._update_local_map(k)
        self._draw(k)  # a re-render in progress reaches it too
        return loop_closed

    def _after_graph_update(self, k: int, full: bool) -> None:
        """Pull estimates (all after a loop closure, else the local window) and the newest marginal."""
        if full:
            est = self.graph.refresh_all()
            idx = np.fromiter(est.keys(), dtype=np.int64, count=len(est))
            self._kf_xyt[idx] = np.array(list(est.values()))
        else:
            for i in range(max(0, k - self.cfg.local_map_keyframes), k + 1):
                self._kf_xyt[i] = self.graph.estimate(i)
        p = self._kf_xyt[k]
        self.pose = (float(p[0]), float(p[1]), float(p[2]))
        self._rel = (0.0, 0.0, 0.0)
        self._rel_path = [0.0, 0.0]
        try:
            self._kf_cov_body = self.graph.marginal_cov(k)
        except Exception:  # noqa: BLE001 - keep the last covariance grown by odometry
            self._kf_cov_body = self._kf_cov_body + self._odom_cov(self.cfg.keyframe_distance_m, 0.0)
        self.cov = se2.rotate_cov(self._kf_cov_body, self.pose[2])

    def _world_points(self, i: int) -> np.ndarray:
        p = self._kf_xyt[i]
        return se2.transform_points((p[0], p[1], p[2]), self._kf_pts[i])

    # --- submaps (local tracking map and loop candidates) ----------------------------------------------------
    def _rel_poses(self, anchor: int, idx) -> np.ndarray:
        """Poses of keyframes ``idx`` in the frame of keyframe ``anchor`` (vectorised)."""
        a = self._kf_xyt[anchor]
        p = self._kf_xyt[np.asarray(idx, dtype=np.int64)]
        c, s = math.cos(a[2]), math.sin(a[2])
        dx, dy = p[:, 0] - a[0], p[:, 1] - a[1]
        return np.column_stack((c * dx + s * dy, -s * dx + c * dy, se2.wrap(p[:, 2] - a[2])))

    def _submap_valid(self, sm: _Submap) -> bool:
        c = self.cfg
        if sm.field is None or not sm.members:
            return False
        d = self._rel_poses(sm.anchor, sm.members) - sm.rel
        return bool(np.all(np.hypot(d[:, 0], d[:, 1]) <= c.submap_refresh_xy_m)
                    and np.all(np.abs(se2.wrap(d[:, 2])) <= c.submap_refresh_theta_rad))  # fmt: skip

    def _submap_build(self, sm: _Submap, pad_m: float) -> None:
        """(Re)build the field from the members at their current poses relative to the anchor."""
        c = self.cfg
        sm.rel = self._rel_poses(sm.anchor, sm.members)
        pts = np.vstack([np.zeros((0, 2))] + [se2.transform_points(tuple(r), self._kf_pts[i])
                                              for r, i in zip(sm.rel, sm.members)])  # fmt: skip
        big = 1e6 if pts.shape[0] else 1.0
        sm.field = LikelihoodField.from_points(pts, (-big, -big, big, big), c.match_resolution_m, c.match_sigma_m,
                                               pad_m=pad_m)  # fmt: skip
        self.submap_builds += 1

    def _local_pad(self) -> float:
        c = self.cfg
        return max(c.match_window_xy_m, c.match_recovery_window_xy_m) + 0.5

    def _submap_add(self, sm: _Submap, i: int) -> None:
        """Splat keyframe ``i`` into the submap (growing its field when the points reach past it)."""
        c = self.cfg
        rel = self._rel_poses(sm.anchor, [i])
        pts = se2.transform_points(tuple(rel[0]), self._kf_pts[i])
        sm.members.append(i)
        sm.rel = np.vstack((sm.rel, rel))
        if pts.shape[0] == 0:
            return
        reach = self._local_pad() + 3.0 * c.match_sigma_m + c.match_resolution_m
        box = (float(pts[:, 0].min()) - reach, float(pts[:, 1].min()) - reach,
               float(pts[:, 0].max()) + reach, float(pts[:, 1].max()) + reach)  # fmt: skip
        if sm.field is None:
            sm.field = LikelihoodField.empty(box, c.match_resolution_m)
        elif not sm.field.covers(box):
            m = c.submap_grow_margin_m
            sm.field = sm.field.grown((box[0] - m, box[1] - m, box[2] + m, box[3] + m))
        sm.field.add_points(pts, c.match_sigma_m)

    def _local_field(self, sm: _Submap) -> LikelihoodField:
        if sm.field is None:
            self._submap_build(sm, self._local_pad())
        return sm.field

    def _update_local_map(self, k: int) -> None:
        """Local map for tracking: a new submap starts every ``local_map_keyframes / 2`` keyframes and takes every
        keyframe until it is ``local_map_keyframes`` old; scans match the oldest live one, which thus holds between
        half and all of the last ``local_map_keyframes`` keyframes. Adding a keyframe splats only its points; a
        submap is rebuilt only when its members moved relative to its anchor (after a loop closure, say)."""
        c = self.cfg
        w = c.local_map_keyframes
        step = max(w // 2, 1)
        for sm in self._local:
            if sm.field is not None and not self._submap_valid(sm):
                self._submap_build(sm, self._local_pad())
            self._submap_add(sm, k)
        if k % step == 0 or not self._local:
            sm = _Submap(k, [], np.zeros((0, 3)), None)
            self._submap_add(sm, k)
            self._local.append(sm)
        self._local = [sm for sm in self._local if sm.anchor > k - w] or self._local[-1:]

    def _loop_submap(self, j: int, limit: int) -> _Submap:
        """Submap of candidate ``j``: the keyframes within ``loop_submap_keyframes`` of an anchor near ``j`` (``j``
        rounded to ``loop_submap_stride``, so that neighbouring candidates share it), below ``limit``. Cached by
        anchor, least recently used evicted, rebuilt when its poses moved relative to the anchor."""
        c = self.cfg
        stride = max(c.loop_submap_stride, 1)
        a = min(int(round(j / stride)) * stride, limit - 1)
        lo, hi = max(0, a - c.loop_submap_keyframes), min(limit, a + c.loop_submap_keyframes + 1)
        sm = self._loop_cache.pop(a, None)
        members = list(range(lo, hi))
        if sm is None or sm.members != members or not self._submap_valid(sm):
            sm = _Submap(a, members, np.zeros((0, 3)), None)
            self._submap_build(sm, c.loop_window_xy_m + 0.5)
        self._loop_cache[a] = sm  # most recently used last
        while len(self._loop_cache) > c.loop_submap_cache:
            self._loop_cache.pop(next(iter(self._loop_cache)))
        return sm

    # --- loop closure --------------------------------------------------------------------------------------
    def _loop_candidates(self, k: int, radius: float, max_n: int) -> list[int]:
        """Older keyframes (at least ``loop_min_keyframe_gap`` back) within ``radius`` of keyframe ``k``, nearest
        first, at most ``max_n`` and spread apart along the graph (vectorised scan of the positions: ~20 us at 5k)."""
        c = self.cfg
        n_old = k - c.loop_min_keyframe_gap
        if n_old <= 0 or max_n <= 0:
            return []
        xy = self._kf_xyt[:n_old, :2]
        d2 = (xy[:, 0] - self._kf_xyt[k, 0]) ** 2 + (xy[:, 1] - self._kf_xyt[k, 1]) ** 2
        near = np.flatnonzero(d2 < radius * radius)
        if near.size == 0:
            return []
        near = near[np.argsort(d2[near], kind="stable")]
        picked: list[int] = []
        spacing = max(2 * c.loop_submap_keyframes, 1)
        for j in near:
            if all(abs(int(j) - q) >= spacing for q in picked):
                picked.append(int(j))
                if len(picked) >= max_n:
                    break
        return picked

    def _search_loops(self, k: int) -> bool:
        c = self.cfg
        wide = (k - self._last_loop_kf >= c.loop_wide_after_keyframes) and k % c.loop_wide_every_keyframes == 0
        if wide:
            radius, max_n = c.loop_wide_radius_m, c.loop_wide_max_candidates
            win, wth, min_score = c.loop_wide_window_xy_m, c.loop_wide_window_theta_rad, c.loop_wide_min_score
        else:
            radius, max_n = c.loop_search_radius_m, c.loop_max_candidates
            win, wth, min_score = c.loop_window_xy_m, c.loop_window_theta_rad, c.loop_min_score
        cands = self._loop_candidates(k, radius, max_n)
        if not cands:
            return False
        mpts = self._match_points(self._kf_pts[k].astype(np.float64))
        if mpts.shape[0] < c.loop_min_points:
            return False
        cur = self._pose(k)
        closed = False
        limit = k - c.loop_min_keyframe_gap // 2
        self.loop_searches += 1
        for j in cands:
            sm = self._loop_submap(j, limit)
            a = sm.anchor
            res = match(
                sm.field, mpts, se2.between(self._pose(a), cur), win, wth, c.loop_step_theta_rad,
                max_levels=c.loop_max_levels, min_score=min_score, cov_scale=c.match_cov_scale,
                sd_floor_xy_m=c.loop_sd_floor_xy_m, sd_floor_theta_rad=c.loop_sd_floor_theta_rad,
                sd_max_xy_m=c.match_sd_max_xy_m, sd_max_theta_rad=c.match_sd_max_theta_rad,
            )  # fmt: skip
            if res.search_score < 0 or res.score < min_score or res.refine_shift_m > 2 * c.match_resolution_m:
                continue
            # matched in the anchor's frame: res.pose is the measurement of k relative to the anchor
            cov = se2.rotate_cov(res.cov, -res.pose[2])
            if self.graph.add_between("loop", a, k, res.pose, cov, robust_k=c.loop_cauchy_k):
                self.loop_closures += 1
                self.loops.append((a, k))
                self._last_loop_kf = k
                closed = True
        return closed

    # --- deferred work -------------------------------------------------------------------------------------
    def _draw(self, k: int) -> None:
        self.grid.integrate(self.pose, self._kf_pts[k], self._kf_free[k])
        self._kf_drawn[k] = self.pose

    def _grid_moved(self) -> bool:
        """Whether some keyframe's estimate moved from where the live grid drew it by ``grid_rerender_shift_m`` or
        ``grid_rerender_shift_rad`` (smaller corrections are not worth a re-render)."""
        c = self.cfg
        n = self.n_kf
        d = self._kf_xyt[:n] - self._kf_drawn[:n]
        return bool(np.any(d[:, 0] ** 2 + d[:, 1] ** 2 > c.grid_rerender_shift_m**2)
                    or np.any(np.abs(se2.wrap(d[:, 2])) > c.grid_rerender_shift_rad))  # fmt: skip

    def _deferred(self) -> None:
        """Grid re-render after loop closures, spread over frames: a blank grid integrates
        ``grid_rerender_chunk_keyframes`` keyframes per scan at their current estimates and replaces the live grid
        once it has caught up with the newest keyframe (scheduled by scan count, so lock-step runs reproduce)."""
        if self._shadow is None and self._rerender_at is not None and self.scans >= self._rerender_at:
            self._shadow = self.grid.blank_copy()
            self._shadow_next = 0
            self._shadow_drawn = self._kf_drawn.copy()
            self._rerender_at = None
            self._last_rerender = self.scans
        if self._shadow is not None:
            end = min(self._shadow_next + self.cfg.grid_rerender_chunk_keyframes, self.n_kf)
            for i in range(self._shadow_next, end):
                p = self._kf_xyt[i]
                self._shadow.integrate((p[0], p[1], p[2]), self._kf_pts[i], self._kf_free[i])
            if self._shadow_drawn.shape[0] < end:
                self._shadow_drawn = np.vstack((self._shadow_drawn, np.zeros_like(self._shadow_drawn)))
            self._shadow_drawn[self._shadow_next : end] = self._kf_xyt[self._shadow_next : end]
            self._shadow_next = end
            if end >= self.n_kf:
                n = self._shadow_drawn.shape[0]
                self._kf_drawn[:n] = self._shadow_drawn[:n]
                self.grid, self._shadow = self._shadow, None
                if self._rerender_at is not None and not self._grid_moved():
                    self._rerender_at = None  # the finished render already drew the poses that triggered it

    def rerender(self) -> None:
        """Rebuild the occupancy grid from all keyframes at their current estimates, now."""
        self.grid.clear()
        for i in range(self.n_kf):
            p = self._kf_xyt[i]
            self.grid.integrate((p[0], p[1], p[2]), self._kf_pts[i], self._kf_free[i])
        self._kf_drawn[: self.n_kf] = self._kf_xyt[: self.n_kf]
        self._rerender_at = None
        self._shadow = None
        self._last_rerender = self.scans

    def finalize(self) -> None:
        """Flush deferred work (offline runs): full estimate, then a grid re-render."""
        if self.n_kf == 0:
            return
        est = self.graph.refresh_all()
        if est:
            idx = np.fromiter(est.keys(), dtype=np.int64, count=len(est))
            self._kf_xyt[idx] = np.array(list(est.values()))
        self.rerender()

    # --- outputs -------------------------------------------------------------------------------------------
    def completeness(self) -> tuple[float, float]:
        """(known / observable cells, known / all cells); the first is NaN without an observable mask."""
        known = self.grid.known
        lit = metrics.completeness_literal(known)
        if self.observable is None:
            return (math.nan, lit)
        return (self._completeness(known), lit)

    def grid_cells(self) -> np.ndarray:
        return self.grid.cells()

    def grid_info(self) -> GridInfo:
        return self.grid.info()

    def trajectory(self) -> np.ndarray:
        """Keyframe poses (N, 3) at their current estimates."""
        return self._kf_xyt[: self.n_kf].copy()

    def scan_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Stamps (M,) and poses (M, 3) of every accepted scan from the current keyframe estimates."""
        n = len(self._scan_stamps)
        out = np.zeros((n, 3))
        kf = np.asarray(self._scan_kf, dtype=np.int64)
        rel = np.asarray(self._scan_rel, dtype=np.float64).reshape(-1, 3)
        base = self._kf_xyt[kf]
        cth, sth = np.cos(base[:, 2]), np.sin(base[:, 2])
        out[:, 0] = base[:, 0] + cth * rel[:, 0] - sth * rel[:, 1]
        out[:, 1] = base[:, 1] + sth * rel[:, 0] + cth * rel[:, 1]
        out[:, 2] = se2.wrap(base[:, 2] + rel[:, 2])
        return np.asarray(self._scan_stamps, dtype=np.float64), out

    def graph_edges(self) -> list[tuple[int, int, bool]]:
        return self.graph.edges()
