import math

import numpy as np
import pytest
from slam_synth import cast, geometry, room

from daslam.slam import se2
from daslam.slam.scan_matcher import LikelihoodField, match, scan_to_points


def _scan_pts(segs, pose, geo, noise=0.0, seed=0):
    r = cast(segs, pose, geo, noise, np.random.default_rng(seed))
    pts, _, _ = scan_to_points(r, geo.angles(), geo.range_min_m, geo.range_max_m, 30.0)
    return pts


def _field(pts_world):
    return LikelihoodField.from_points(pts_world, (-5, -5, 15, 13), 0.05, 0.05, pad_m=1.0)


@pytest.mark.parametrize("offset", [(0.08, -0.06, math.radians(3)), (-0.1, 0.1, math.radians(-5))])
def test_matcher_recovers_known_transform(offset):
    segs, geo = room(), geometry()
    a = (4.0, 4.0, 0.3)
    b = se2.compose(a, (0.25, 0.1, 0.15))  # true pose of the second scan
    fa = _field(se2.transform_points(a, _scan_pts(segs, a, geo, 0.01, 1)))
    pts_b = _scan_pts(segs, b, geo, 0.01, 2)
    prior = (b[0] + offset[0], b[1] + offset[1], b[2] + offset[2])
    res = match(fa, pts_b, prior, 0.15, math.radians(6), math.radians(0.5))
    err = se2.between(b, res.pose)
    assert math.hypot(err[0], err[1]) < 0.02 and abs(err[2]) < math.radians(0.5), (res, err)
    assert res.score > 0.7
    ev = np.linalg.eigvalsh(res.cov)
    assert np.all(ev > 0) and math.sqrt(ev.max()) < 0.2


def test_wide_branch_and_bound_finds_large_offset():
    segs, geo = room(), geometry()
    a = (5.0, 3.5, -0.4)
    fa = _field(se2.transform_points(a, _scan_pts(segs, a, geo)))
    pts = _scan_pts(segs, a, geo)
    prior = (a[0] - 0.9, a[1] + 0.7, a[2] + math.radians(14))
    res = match(fa, pts, prior, 1.5, math.radians(20), math.radians(0.5), max_levels=5, min_score=0.3)
    err = se2.between(a, res.pose)
    assert math.hypot(err[0], err[1]) < 0.02 and abs(err[2]) < math.radians(0.5)
    # nothing reaches an impossible minimum score: reported as a failed search
    bad = match(fa, pts, prior, 0.2, 0.02, math.radians(0.5), max_levels=2, min_score=0.99)
    assert bad.search_score < 0


def test_scan_to_points_filters():
    ang = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
    r = np.array([1.0, np.nan, -1.0, np.inf, 80.0, 81.83, 0.05], dtype=np.float32)
    pts, no_ret, invalid = scan_to_points(r, ang, 0.1, 80.0, 30.0)
    assert pts.shape == (1, 2) and np.allclose(pts[0], [1.0, 0.0])
    assert sorted(no_ret.tolist()) == [1.5, 2.0, 2.5]  # inf, at range_max, above range_max (Intel's 81.83)
    assert invalid == 3  # nan, negative, below range_min
