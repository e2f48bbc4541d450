import numpy as np
import pytest

from daslam.shared.messages import GridInfo
from daslam.slam.grid import OccupancyGrid


def test_single_beam_hand_computed():
    g = OccupancyGrid(1.0, info=GridInfo(width=5, height=5, resolution_m=1.0, origin_x_m=0.0, origin_y_m=0.0),
                      l_hit=0.85, l_miss=-0.4, l_min=-2.0, l_max=3.5)  # fmt: skip
    # sensor at the centre of cell (col 0, row 2), a hit 3 m ahead lands in col 3
    g.integrate((0.5, 2.5, 0.0), np.array([[3.0, 0.0]]), np.zeros((0, 2)))
    cells = g.cells()
    row = cells[2]
    assert row[0] == row[1] == row[2] == round(100 / (1 + np.exp(0.4)))  # 40: free once
    assert row[3] == round(100 / (1 + np.exp(-0.85)))  # 70: hit once
    assert row[4] == -1
    assert (cells[[0, 1, 3, 4]] == -1).all()
    assert g.known.sum() == 4
    # a free-only end (no-return beam) clears its end cell too, and a later hit wins in its own scan
    g.integrate((0.5, 2.5, 0.0), np.array([[1.0, 0.0]]), np.array([[3.0, 0.0]]))
    assert g.logodds[2, 1] == pytest.approx(-0.4 + 0.85, abs=1e-6)  # hit in this scan beats the crossing free beam
    assert g.logodds[2, 3] == pytest.approx(0.85 - 0.4, abs=1e-6)
    # clamping
    for _ in range(20):
        g.integrate((0.5, 2.5, 0.0), np.array([[3.0, 0.0]]), np.zeros((0, 2)))
    assert g.logodds[2, 3] == np.float32(3.5) and g.logodds[2, 0] == np.float32(-2.0)


def test_beam_leaving_fixed_grid_is_clipped():
    g = OccupancyGrid(1.0, info=GridInfo(width=3, height=3, resolution_m=1.0, origin_x_m=0.0, origin_y_m=0.0))
    g.integrate((1.5, 1.5, 0.0), np.array([[10.0, 0.0]]), np.zeros((0, 2)))
    assert g.shape == (3, 3)
    assert g.known[1].tolist() == [False, True, True]


def test_growing_grid_keeps_cells_aligned():
    g = OccupancyGrid(0.5, center=(0.0, 0.0), initial_half_size_m=2.0, margin_m=2.0)
    g.integrate((0.0, 0.0, 0.0), np.array([[1.0, 0.0]]), np.zeros((0, 2)))
    before = g.cells().copy()
    info0 = g.info()
    g.integrate((0.0, 0.0, np.pi), np.array([[5.0, 0.0]]), np.zeros((0, 2)))  # hit at x = -5: grows left
    info1 = g.info()
    assert info1.origin_x_m < -5.0 and info1.width > info0.width
    shift = round((info0.origin_x_m - info1.origin_x_m) / 0.5)
    row = round((0.0 - info1.origin_y_m) / 0.5)
    col_hit = round((1.0 - info1.origin_x_m) / 0.5 - 0.5 + 0.5)
    assert g.cells()[row, col_hit] == before[round((0.0 - info0.origin_y_m) / 0.5), col_hit - shift]
    assert g.cells()[row, int((-5.0 - info1.origin_x_m) / 0.5)] > 50
