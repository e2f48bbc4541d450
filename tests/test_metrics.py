import math

import numpy as np
import pytest

from daslam.shared import metrics


def test_d_optimality_and_entropy_known_matrices():
    cov = np.diag([1.0, 4.0, 16.0])
    assert metrics.d_optimality(cov) == pytest.approx(4.0)  # (1*4*16)^(1/3)
    assert metrics.pose_entropy(np.eye(3)) == pytest.approx(1.5 * math.log(2 * math.pi * math.e))
    # entropy = 0.5 log((2 pi e)^3 det)
    assert metrics.pose_entropy(cov) == pytest.approx(0.5 * math.log((2 * math.pi * math.e) ** 3 * 64.0))
    # rotation invariance
    r = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert metrics.d_optimality(r @ cov @ r.T) == pytest.approx(4.0)
    assert metrics.d_optimality(np.diag([1.0, 0.0, 1.0])) == math.inf
    assert metrics.pose_entropy(np.diag([1.0, -1.0, 1.0])) == math.inf


def test_completeness_hand_grid():
    known = np.array([[1, 1, 0], [0, 1, 0]], dtype=bool)
    observable = np.array([[1, 1, 1], [0, 1, 1]], dtype=bool)
    assert metrics.completeness(known, observable) == pytest.approx(3 / 5)
    assert metrics.completeness_literal(known) == pytest.approx(3 / 6)
    assert metrics.completeness(known, np.zeros_like(known)) == 0.0
    assert metrics.known_mask(np.array([-1, 0, 100], dtype=np.int8)).tolist() == [False, True, True]
    with pytest.raises(ValueError):
        metrics.completeness(known, observable[:, :2])


def test_completeness_meter_tolerates_the_wall_face_only():
    # a 6x6 room: the outer ring is wall (surface), the 4x4 inside free; beyond the grid edge is unobservable
    observable = np.ones((6, 6), dtype=bool)
    meter = metrics.CompletenessMeter(observable)
    assert meter.surface.sum() == 20 and not meter.surface[1:5, 1:5].any()
    known = np.zeros((6, 6), dtype=bool)
    known[1:5, 1:5] = True  # every free cell seen, no wall cell touched: the faces count by their free neighbour
    assert meter(known) == pytest.approx(1.0)
    assert metrics.completeness(known, observable) == pytest.approx(16 / 36)
    known[2, 2] = False  # an interior cell needs to be known itself
    assert meter(known) == pytest.approx(35 / 36)
    known[1:5, 1] = False  # the wall column beside an unseen free column is no longer tolerated, except corners
    # wall cells (0..5, 0): rows 0 and 5 are corners whose 3x3 holds only unknown cells now; rows 1..4 too
    assert meter(known) == pytest.approx((36 - 1 - 4 - 6) / 36)
    assert metrics.CompletenessMeter(np.zeros((3, 3), dtype=bool))(np.ones((3, 3), dtype=bool)) == 0.0
    with pytest.raises(ValueError, match="differ in shape"):
        meter(known[:, :2])


def _traj(n=20):
    t = np.arange(n, dtype=float)
    poses = np.column_stack((np.cos(t / 5) * 3, np.sin(t / 5) * 3, t / 5 + math.pi / 2))
    return t, poses


def _rel_between(p1, p2):
    c, s = math.cos(p1[2]), math.sin(p1[2])
    dx, dy = p2[0] - p1[0], p2[1] - p1[1]
    return (c * dx + s * dy, -s * dx + c * dy, (p2[2] - p1[2] + math.pi) % (2 * math.pi) - math.pi)


def test_relation_errors_zero_for_truth_and_known_error():
    t, poses = _traj()
    rel = np.array([(t[i], t[i + 3], *_rel_between(poses[i], poses[i + 3])) for i in range(15)])
    e = metrics.relation_errors((t, poses), rel)
    assert e.used == 15 and e.missing == 0
    assert np.allclose(e.trans_m, 0, atol=1e-12) and np.allclose(e.rot_rad, 0, atol=1e-12)
    # a reference that says "0.1 m further along x of pose t1" with the same heading change: error 0.1 m
    r2 = rel.copy()
    r2[:, 2] += 0.1
    e2 = metrics.relation_errors((t, poses), r2)
    assert np.allclose(e2.trans_m, 0.1)
    # heading error of 2 degrees
    r3 = rel.copy()
    r3[:, 4] += math.radians(2)
    e3 = metrics.relation_errors({float(a): tuple(p) for a, p in zip(t, poses)}, r3)
    assert np.allclose(np.degrees(e3.rot_rad), 2.0)
    s = e3.summary()
    assert s["rot_err_mean_deg"] == pytest.approx(2.0) and s["relations"] == 15


def test_relation_errors_counts_missing_stamps():
    t, poses = _traj()
    rel = np.array(
        [(t[0], t[1], 0, 0, 0), (t[0] + 0.0005, t[2], 0, 0, 0), (100.0, t[2], 0, 0, 0), (t[1], 5.002, 0, 0, 0)]
    )
    e = metrics.relation_errors((t, poses), rel)
    assert e.used == 2 and e.missing == 2
    assert 100.0 in e.missing_stamps and 5.002 in e.missing_stamps
    assert metrics.relation_errors((np.zeros(0), np.zeros((0, 3))), rel).missing == 4


def test_load_relations(tmp_path):
    p = tmp_path / "r.relations"
    p.write_text("1.0 2.0 0.5 -0.25 0 0 0 0.1\n# comment\n\n3 4 1 1 0 0 0 -3\n")
    r = metrics.load_relations(p)
    assert r.shape == (2, 5) and r[0].tolist() == [1.0, 2.0, 0.5, -0.25, 0.1]


def test_ate_plain_and_aligned():
    rng = np.random.default_rng(1)
    truth = rng.uniform(-5, 5, (50, 2))
    assert metrics.ate(truth, truth) == 0.0
    th = 0.3
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    est = truth @ rot.T + np.array([1.0, -2.0])
    assert metrics.ate(est, truth) > 1.0
    assert metrics.ate(est, truth, align=True) == pytest.approx(0.0, abs=1e-9)
    shifted = truth + np.array([0.3, 0.4])
    assert metrics.ate(shifted, truth) == pytest.approx(0.5)


def test_nees():
    assert metrics.nees(np.array([1.0, 0.0, 0.0]), np.diag([4.0, 1.0, 1.0])) == pytest.approx(0.25)


def test_closed_form_3x3_agrees_with_the_eigenvalues():
    rng = np.random.default_rng(0)
    for k in range(300):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        ev = 10.0 ** rng.uniform(-9, 0, size=3)  # condition numbers up to 1e9: the cofactor det lost 9% here
        cov = q @ np.diag(ev) @ q.T
        cov[0, 1] += 1e-3 * ev.min()  # a slightly asymmetric input: both paths use the symmetric part
        sym = 0.5 * (cov + cov.T)
        ref = np.linalg.eigvalsh(sym)
        assert metrics.d_optimality(cov) == pytest.approx(float(np.exp(np.mean(np.log(ref)))), rel=1e-6)
        assert metrics.pose_entropy(cov) == pytest.approx(
            0.5 * (3 * math.log(2 * math.pi * math.e) + float(np.sum(np.log(ref)))), abs=1e-6)
    indefinite = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # det < 0 ...
    assert metrics.d_optimality(indefinite) == math.inf
    assert metrics.d_optimality(-np.eye(3)) == math.inf  # ... and det < 0 with a negative corner
    assert metrics.d_optimality(np.diag([-1.0, -1.0, 1.0])) == math.inf  # det > 0 but not positive definite
    assert metrics.pose_entropy(np.full((3, 3), np.nan)) == math.inf
    assert metrics.d_optimality(np.diag([1.0, 4.0])) == pytest.approx(2.0)  # other sizes: the eigenvalue path
