"""Message round trips and decode errors."""

import math

import numpy as np
import pytest

from daslam.shared import messages as msg


def _frame(beams=360, **kw):
    geo = msg.ScanGeometry(0.0, 2 * math.pi / beams, 0.12, 3.5, beams)
    ranges = np.linspace(0.2, 3.0, beams).astype(np.float32)
    ranges[5] = np.inf
    base = dict(episode=3, seq=7, sim_time_s=0.7, odom_x_m=1.0, odom_y_m=2.0, odom_theta_rad=0.5, v_mps=0.5,
                w_radps=0.0, collided=False, geometry=geo, ranges=msg.f32_bytes(ranges))
    base.update(kw)
    return msg.Frame(**base), ranges


def test_frame_round_trip_keeps_every_field_and_inf():
    frame, ranges = _frame()
    back = msg.decode(msg.encode(frame), msg.Frame)
    assert back == frame
    np.testing.assert_array_equal(back.ranges_array(), ranges)
    assert np.isinf(back.ranges_array()[5])


def test_every_message_type_round_trips():
    info = msg.GridInfo(200, 200, 0.05, -1.0, -2.0)
    cells = np.full((200, 200), -1, np.int8)
    cells[10, 20] = 100
    samples = [
        msg.Cmd(episode=1, seq=2, v_mps=0.5, w_radps=-0.3),
        msg.Truth(episode=1, seq=2, sim_time_s=0.2, x_m=1, y_m=2, theta_rad=3, clearance_m=0.4),
        msg.SimReset(episode=1, map="env1", seed=4, start_index=2, start_pose=(1.0, 2.0, 0.0)),
        msg.SimResetReply(episode=1, ok=True, start_pose=(1.0, 2.0, 0.0), grid=info, observable=b"\x01"),
        msg.SlamReset(episode=1, start_pose=(0.0, 0.0, 0.0), grid=info),
        msg.SlamResetReply(episode=1, ok=False, error="x"),
        msg.SlamState(episode=1, seq=2, sim_time_s=0.2, x_m=0, y_m=0, theta_rad=0, cov=(1,) * 9, d_opt=1e-3,
                      entropy=-5.0, completeness=0.5, completeness_literal=0.3, keyframes=3, loop_closures=1),
        msg.Grid(episode=1, seq=2, info=info, cells=cells.tobytes()),
    ]
    for m in samples:
        assert msg.decode(msg.encode(m), type(m)) == m
    grid = msg.decode(msg.encode(samples[-1]), msg.Grid)
    assert grid.cells_array()[10, 20] == 100


def test_mask_packing_round_trips():
    info = msg.GridInfo(13, 7, 0.05, 0.0, 0.0)
    mask = np.random.default_rng(0).random((7, 13)) > 0.5
    np.testing.assert_array_equal(msg.unpack_mask(msg.pack_mask(mask), info), mask)


@pytest.mark.parametrize(
    "data, needle",
    [
        (b"", "not MessagePack"),
        (b"\xc1\xc1\xc1", "not MessagePack"),
        (b"garbage bytes", "frame"),
        (msg.encode(msg.Cmd(episode=1, seq=1, v_mps=0.0, w_radps=0.0)), "frame"),
    ],
)
def test_bad_bytes_raise_the_one_decode_error(data, needle):
    with pytest.raises(msg.MessageDecodeError, match=needle):
        msg.decode(data, msg.Frame)


def test_truncated_frame_is_a_decode_error():
    data = msg.encode(_frame()[0])
    with pytest.raises(msg.MessageDecodeError, match="truncated"):
        msg.decode(data[:-10], msg.Frame)


def test_beam_count_that_disagrees_with_geometry_is_rejected():
    frame, _ = _frame()
    bad = msg.Frame(**{**{f: getattr(frame, f) for f in frame.__struct_fields__}, "ranges": frame.ranges[:-8]})
    with pytest.raises(msg.MessageDecodeError, match="360 declared beams"):
        msg.decode(msg.encode(bad), msg.Frame)


def test_other_schema_version_is_named():
    cmd = msg.Cmd(schema=msg.SCHEMA + 1, episode=1, seq=1, v_mps=0.0, w_radps=0.0)
    with pytest.raises(msg.MessageDecodeError, match="schema version"):
        msg.decode(msg.encode(cmd), msg.Cmd)


def test_grid_size_mismatch_is_rejected():
    info = msg.GridInfo(10, 10, 0.05, 0.0, 0.0)
    with pytest.raises(msg.MessageDecodeError, match="10x10"):
        msg.decode(msg.encode(msg.Grid(episode=1, seq=1, info=info, cells=b"\x00" * 99)), msg.Grid)
