import math
from pathlib import Path

import numpy as np
import pytest
from slam_synth import cast, geometry, room

from daslam.shared.config import SlamConfig
from daslam.shared.messages import GridInfo
from daslam.slam import se2
from daslam.slam.core import Slam
from daslam.slam.graph import PoseGraph

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "slam"


def _drive(n=120, seed=0):
    """Truth and noisy odometry along a loop in the synthetic room (0.1 s steps)."""
    rng = np.random.default_rng(seed)
    truth, odom = [(2.0, 1.2, 0.0)], [(0.0, 0.0, 0.0)]
    for k in range(n):
        v, w = 0.5, (0.45 if (k // 30) % 2 else 0.25)
        step = (v * 0.1, 0.0, w * 0.1)
        truth.append(se2.compose(truth[-1], step))
        noisy = (step[0] * (1 + rng.normal(0, 0.05)), rng.normal(0, 0.002), step[2] + rng.normal(0, 0.01))
        odom.append(se2.compose(odom[-1], noisy))
    return truth, odom


def test_slam_tracks_better_than_odometry():
    segs, geo = room(), geometry()
    truth, odom = _drive()
    slam = Slam(SlamConfig())
    slam.reset(truth[0])
    rng = np.random.default_rng(3)
    err_slam, err_odom = [], []
    o0 = odom[0]
    for k, (t, o) in enumerate(zip(truth, odom)):
        est = slam.process(cast(segs, t, geo, 0.01, rng), geo, o, 0.1 * k)
        assert est.status == "ok", est.status
        assert np.all(np.linalg.eigvalsh(est.cov) > 0) and math.isfinite(est.d_opt) and math.isfinite(est.entropy)
        err_slam.append(math.hypot(est.pose[0] - t[0], est.pose[1] - t[1]))
        dead = se2.compose(truth[0], se2.between(o0, o))
        err_odom.append(math.hypot(dead[0] - t[0], dead[1] - t[1]))
    assert max(err_slam) < 0.05, max(err_slam)
    assert max(err_odom) > 3 * max(err_slam)
    assert est.keyframes > 10
    stamps, poses = slam.scan_trajectory()
    assert poses.shape == (len(truth), 3)
    assert slam.trajectory().shape == (est.keyframes, 3)
    edges = slam.graph_edges()
    assert len(edges) >= 2 * (est.keyframes - 1) - 1 and all(len(e) == 3 for e in edges)
    cells = slam.grid_cells()
    assert cells.dtype == np.int8 and (cells >= 0).sum() > 1000 and cells.max() > 50
    assert math.isnan(slam.completeness()[0]) and 0 < slam.completeness()[1] <= 1


def test_fixed_grid_and_observable_completeness():
    segs, geo = room(), geometry()
    info = GridInfo(width=200, height=160, resolution_m=0.05, origin_x_m=0.0, origin_y_m=0.0)
    obs = np.zeros((160, 200), dtype=bool)
    obs[10:150, 10:190] = True
    slam = Slam(SlamConfig())
    slam.reset((5.0, 4.0, 0.0), grid=info, observable=obs)
    for k in range(3):
        slam.process(cast(segs, (5.0, 4.0, 0.0), geo), geo, (0.0, 0.0, 0.0), float(k))
    assert slam.grid_info() == info
    against, literal = slam.completeness()
    assert 0.3 < against <= 1.0 and 0 < literal < against
    with pytest.raises(ValueError):
        slam.reset((0.0, 0.0, 0.0), grid=info, observable=obs[:, :10])


def test_bad_input_is_rejected_and_counted():
    segs, geo = room(), geometry()
    slam = Slam(SlamConfig())
    slam.reset((5.0, 4.0, 0.0))
    good = cast(segs, (5.0, 4.0, 0.0), geo)
    assert slam.process(good, geo, (0, 0, 0), 1.0).status == "ok"
    before = slam.pose
    est = slam.process(good[:-3], geo, (0, 0, 0), 1.1)
    assert est.status.startswith("rejected frame") and est.rejected == 1
    est = slam.process(good, geo, (0, 0, 0), 1.0)  # not after the last stamp
    assert est.rejected_detail["out_of_order"] == 1
    est = slam.process(good, geo, (float("nan"), 0, 0), 1.2)
    assert est.rejected_detail["bad_odometry"] == 1
    assert est.rejected == 3 and slam.pose == before
    noisy = good.copy()
    noisy[::7] = np.nan
    noisy[1::11] = -2.0
    est = slam.process(noisy, geo, (0, 0, 0), 1.3)
    assert est.status == "ok" and est.rejected_detail["invalid_beams"] > 50  # beams filtered, frame fine
    assert math.hypot(est.pose[0] - 5.0, est.pose[1] - 4.0) < 0.02
    est = slam.process(good, geo, (50.0, 0, 0), 1.4)  # 50 m in 0.1 s: a glitch, re-anchored
    assert est.rejected_detail["odom_jump"] == 1 and math.hypot(est.pose[0] - 5.0, est.pose[1] - 4.0) < 0.02
    est = slam.process(good, geo, (50.0, 0, 0), 1.5)
    assert est.rejected_detail["odom_jump"] == 1 and est.status == "ok"
    empty = np.full(geo.beams, np.inf, dtype=np.float32)
    est = slam.process(empty, geo, (50.0, 0, 0), 1.6)
    assert "odometry only" in est.status and est.rejected_detail["few_points"] == 1
    assert slam.graph.rebuilds == 0 and slam.graph.refused == 0


def test_graph_refuses_bad_factors_and_rebuilds():
    g = PoseGraph()
    assert g.add_pose(0, (0, 0, 0)) and g.add_prior(0, (0, 0, 0), np.eye(3) * 1e-6)
    assert not g.add_between("odom", 0, 5, (1, 0, 0), np.eye(3))  # key 5 has no value
    assert not g.add_between("odom", 0, 0, (1, 0, 0), np.eye(3))
    assert not g.add_pose(0, (1, 1, 1))  # duplicate
    assert g.refused == 3
    assert g.add_pose(1, (1.0, 0, 0)) and g.add_between("odom", 0, 1, (1.0, 0, 0), np.eye(3) * 0.01)
    assert g.update() == ""
    real = g.isam

    class Exploding:
        def update(self, *a, **k):
            raise RuntimeError("simulated iSAM2 failure")

    g.isam = Exploding()
    g.add_pose(2, (2.0, 0, 0))
    g.add_between("odom", 1, 2, (1.0, 0, 0), np.eye(3) * 0.01)
    status = g.update()
    assert status.startswith("isam2 rebuilt") and g.rebuilds == 1 and g.isam is not real
    assert np.allclose(g.estimate(2), (2.0, 0, 0), atol=1e-6)
    assert g.marginal_cov(2)[0, 0] > g.marginal_cov(1)[0, 0]


@pytest.mark.skipif(not (DATA / "intel.sort.bag").is_file(), reason=f"Intel log not found at {DATA} (../shared data)")
def test_intel_first_300_s_relation_error():
    from daslam.slam.offline import run_slam_eval

    out = run_slam_eval(DATA / "intel.sort.bag", DATA / "intel.relations", SlamConfig(), progress=False, t_max_s=300)
    assert out["relations"] > 150 and out["relations_missing"] == 0
    assert out["trans_err_mean_m"] < 0.035, out  # measured 0.019 m
    assert out["rot_err_mean_deg"] < 0.6, out
    assert out["realtime_factor"] > 5


def test_service_warm_up_compiles_then_leaves_a_fresh_slam():
    from daslam.shared import messages as msg
    from daslam.slam.main import _box_room_ranges, warm_up

    geo = msg.ScanGeometry(0.0, 2 * math.pi / 360, 0.12, 3.5, 360)
    ranges = _box_room_ranges((0.5, 0.0, 0.0), geo, 2.5)
    assert ranges[0] == pytest.approx(2.0) and ranges[90] == pytest.approx(2.5) and ranges[180] == pytest.approx(3.0)
    slam = Slam(SlamConfig())
    seen = []
    real_reset = slam.reset
    slam.reset = lambda *a, **k: (seen.append(getattr(slam, "n_kf", 0)), real_reset(*a, **k))
    assert warm_up(slam, geo) > 0
    assert seen == [0, 12] and slam.n_kf == 0  # it made keyframes, then dropped them
