"""Maps: the map_server loader, its errors, and the four built-in environments of the paper."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from daslam.maps import MapError, OccupancyMap, builtin_maps, load_map, save_map
from daslam.maps import generate
from daslam.shared.messages import GridInfo

DATA_MAPS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "maps"
SANDBOX = DATA_MAPS / "tb3_sandbox.yaml"
needs_sandbox = pytest.mark.skipif(not SANDBOX.is_file(), reason=f"shared map data not present at {SANDBOX}")

# Section V.A / VI of the paper: (width along x, height along y) in metres, outer walls included.
PAPER_SIZES = {"env1": (5.0, 5.6), "env2": (7.5, 7.5), "env3": (8.9, 10.2), "env4": (5.8, 8.8)}
ENVS = sorted(PAPER_SIZES)

GOOD_YAML = """\
image: {image}
resolution: 0.1
origin: [1.0, 2.0, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
"""


def write_pgm(path: Path, rows: list[list[int]] | np.ndarray) -> Path:
    """Write an 8-bit P5 PGM; ``rows`` in image order (row 0 is the TOP of the map)."""
    Image.fromarray(np.asarray(rows, dtype=np.uint8), mode="L").save(path)
    return path


def room(h: int = 12, w: int = 10, wall: int = 1) -> np.ndarray:
    """A walled room in image order: occupied (0) border, free (254) inside."""
    img = np.full((h, w), 254, dtype=np.uint8)
    img[:wall, :] = img[-wall:, :] = img[:, :wall] = img[:, -wall:] = 0
    return img


def write_map(tmp_path: Path, img: np.ndarray, extra: str = "", yaml_text: str | None = None, name="m") -> Path:
    write_pgm(tmp_path / f"{name}.pgm", img)
    y = tmp_path / f"{name}.yaml"
    y.write_text((yaml_text if yaml_text is not None else GOOD_YAML.format(image=f"{name}.pgm")) + extra)
    return y


# --- good files ----------------------------------------------------------------------------------------------
def test_builtin_names():
    assert builtin_maps() == ["env1", "env2", "env3", "env4"]


@pytest.mark.parametrize("name", ENVS)
def test_builtin_loads(name):
    m = load_map(name)
    assert isinstance(m, OccupancyMap)
    assert m.name == name and m.source.name == f"{name}.yaml"
    assert load_map(name.upper()).width == m.width  # names are case-insensitive
    assert load_map(str(m.source)).height == m.height  # and the same file loads by path
    assert m.resolution_m == 0.05 and (m.origin_x_m, m.origin_y_m) == (0.0, 0.0)
    assert m.occupied.shape == m.free.shape == m.unknown.shape == (m.height, m.width)
    assert not m.unknown.any()  # the built-ins are fully known
    assert m.start_poses_from_file and len(m.start_poses) >= 4
    assert m.grid_info() == GridInfo(width=m.width, height=m.height, resolution_m=0.05, origin_x_m=0.0, origin_y_m=0.0)
    assert m.description


@pytest.mark.parametrize("name", ENVS)
def test_builtin_sizes_match_paper(name):
    m = load_map(name)
    want_w, want_h = PAPER_SIZES[name]
    w, h = m.size_m
    assert abs(w - want_w) <= m.resolution_m + 1e-9, (w, want_w)
    assert abs(h - want_h) <= m.resolution_m + 1e-9, (h, want_h)


@pytest.mark.parametrize("name", ENVS)
def test_builtin_walls(name):
    occ = load_map(name).occupied
    # outer boundary walls, at least 2 cells (0.10 m) thick all round
    assert occ[:2, :].all() and occ[-2:, :].all() and occ[:, :2].all() and occ[:, -2:].all()
    # no wall anywhere is thinner than 2 cells: every occupied cell lies in a fully occupied 2 x 2 block
    block = occ[:-1, :-1] & occ[1:, :-1] & occ[:-1, 1:] & occ[1:, 1:]
    in_block = np.zeros_like(occ)
    for dr in (0, 1):
        for dc in (0, 1):
            in_block[dr : dr + block.shape[0], dc : dc + block.shape[1]] |= block
    assert (in_block == occ).all()


@pytest.mark.parametrize("name", ENVS)
def test_builtin_free_space_one_region_and_starts(name):
    m = load_map(name)
    from scipy import ndimage

    _, n = ndimage.label(m.free)
    assert n == 1, f"{name}: {n} separate free regions"
    for x, y, yaw in m.start_poses:
        assert m.is_free(x, y)
        assert m.clearance_at(x, y) >= 0.35, (x, y, m.clearance_at(x, y))
        assert -math.pi <= yaw <= math.pi


@pytest.mark.parametrize("name", ENVS)
def test_corridor_rule(name):
    """Every passage is at least 0.8 m clear: a 0.8 m disc (cells sampled at their centres) can travel between all
    its placements in one piece, and it touches every reachable free cell except the corners of rooms that no disc
    fills (each such patch is about 0.4^2 (1 - pi/4) = 0.034 m^2)."""
    report = generate.measure(load_map(name), corridor_m=0.8)
    assert report.disc_components == 1
    assert report.disc_coverage >= 0.97
    assert report.largest_uncovered_m2 <= 0.035


def test_corridor_check_catches_narrow_passages(tmp_path):
    """The check above is not vacuous: a 0.7 m door splits the disc's placements, a 0.6 m slit stays uncovered."""
    res = 0.05
    base = np.zeros((60, 100), dtype=bool)  # 5 m x 3 m, row 0 at the bottom
    base[:2, :] = base[-2:, :] = base[:, :2] = base[:, -2:] = True
    door = base.copy()
    door[:, 50:52] = True
    door[20:34, 50:52] = False  # a 0.7 m door between two rooms
    m = load_map(save_map(tmp_path / "door.yaml", door, resolution_m=res, start_poses=[(1.0, 1.5, 0.0)]))
    assert generate.measure(m).disc_components == 2
    door[20:36, 50:52] = False  # widened to 0.8 m
    m = load_map(save_map(tmp_path / "door.yaml", door, resolution_m=res, start_poses=[(1.0, 1.5, 0.0)]))
    assert generate.measure(m).disc_components == 1
    slit = base.copy()
    slit[40:, 40:42] = slit[40:, 54:56] = True  # a 0.6 m wide, 0.9 m deep slit down from the top wall
    m = load_map(save_map(tmp_path / "slit.yaml", slit, resolution_m=res, start_poses=[(1.0, 1.5, 0.0)]))
    report = generate.measure(m)
    assert report.disc_components == 1 and report.largest_uncovered_m2 > 0.3


def test_generated_files_are_up_to_date():
    assert generate.main(["--check"]) == 0, "run: python -m daslam.maps.generate"


@needs_sandbox
def test_tb3_sandbox_loads_fast():
    t0 = time.perf_counter()
    m = load_map(SANDBOX)
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.2, f"loading took {elapsed:.3f} s"
    assert (m.width, m.height, m.resolution_m, m.origin_x_m, m.origin_y_m) == (384, 384, 0.05, -10.0, -10.0)
    raw = np.asarray(Image.open(DATA_MAPS / "tb3_sandbox.pgm"))
    assert m.occupied.sum() == (raw == 0).sum() and m.free.sum() == (raw == 254).sum()
    assert m.unknown.sum() == (raw == 205).sum()
    assert not m.start_poses_from_file and len(m.start_poses) == 1
    x, y, yaw = m.start_poses[0]
    assert m.is_free(x, y) and yaw == 0.0 and m.clearance_at(x, y) > 0.5
    obs = m.observable_mask(m.start_poses[0])
    assert obs[m.free].mean() > 0.99 and not (obs & m.unknown).any()


# --- semantics -----------------------------------------------------------------------------------------------
def test_pixel_values_and_thresholds(tmp_path):
    img = np.array([[254, 0, 205, 255], [100, 200, 230, 180]], dtype=np.uint8)
    m = load_map(write_map(tmp_path, img))
    top = m.height - 1  # image row 0 is the map's top row
    assert m.free[top].tolist() == [True, False, False, True]
    assert m.occupied[top].tolist() == [False, True, False, False]
    assert m.unknown[top].tolist() == [False, False, True, False]
    # p = (255 - v) / 255: 100 -> 0.61 unknown, 200 -> 0.216 unknown, 230 -> 0.098 free, 180 -> 0.29 unknown
    assert m.free[0].tolist() == [False, False, True, False]
    assert m.occupied[0].tolist() == [False, False, False, False]
    neg = load_map(write_map(tmp_path, img, yaml_text=GOOD_YAML.format(image="n.pgm").replace("negate: 0", "negate: 1"),
                             name="n"))
    assert neg.occupied[top].tolist() == [True, False, True, True]  # negate: p = v / 255, white is occupied
    assert neg.free[top].tolist() == [False, True, False, False]


def test_row_orientation(tmp_path):
    img = np.full((6, 4), 254, dtype=np.uint8)
    img[0, 0] = 0  # the image's top-left pixel
    m = load_map(write_map(tmp_path, img))
    assert m.occupied[m.height - 1, 0] and m.occupied.sum() == 1
    assert m.cell_center(m.height - 1, 0) == pytest.approx((1.05, 2.55))  # origin (1, 2), 0.1 m cells
    assert m.cell_of(1.05, 2.55) == (5, 0)
    assert m.cell_of(1.0, 2.0) == (0, 0) and m.cell_of(0.99, 2.0) == (0, -1)
    assert not m.contains(0.99, 2.0) and m.contains(1.39, 2.59)
    rows, cols = m.cell_of(np.array([1.05, 1.35]), np.array([2.05, 2.55]))
    assert rows.tolist() == [0, 5] and cols.tolist() == [0, 3]


def test_png_and_relative_image_path(tmp_path):
    sub = tmp_path / "images"
    sub.mkdir()
    rgb = np.zeros((5, 7, 3), dtype=np.uint8)
    rgb[..., :] = 254
    rgb[0, 0] = (0, 0, 0)
    rgb[4, 6] = (205, 205, 205)
    Image.fromarray(rgb, mode="RGB").save(sub / "m.png")
    y = tmp_path / "m.yaml"
    y.write_text(GOOD_YAML.format(image="images/m.png"))
    m = load_map(y)
    assert (m.width, m.height) == (7, 5)
    assert m.occupied[4, 0] and m.unknown[0, 6] and m.free.sum() == 33
    # an absolute image path works from anywhere
    (tmp_path / "abs.yaml").write_text(GOOD_YAML.format(image=str(sub / "m.png")))
    assert load_map(tmp_path / "abs.yaml").free.sum() == 33


def test_unknown_cells_are_solid(tmp_path):
    img = room(8, 8)
    img[3, 3] = 205
    m = load_map(write_map(tmp_path, img))
    assert (m.solid == (m.occupied | m.unknown)).all()
    row = m.height - 1 - 3
    assert m.solid[row, 3] and not m.occupied[row, 3]
    c = m.clearance_m()
    assert c[row, 3] == 0.0 and c[row, 4] == pytest.approx(0.05)  # half a 0.1 m cell from the unknown cell
    assert not c.flags.writeable and not m.occupied.flags.writeable


def test_default_start_is_free_with_max_clearance(tmp_path):
    img = np.full((20, 30), 254, dtype=np.uint8)
    img[0, :] = img[-1, :] = img[:, 0] = img[:, -1] = 0
    img[:, 8] = 0  # a small room on the left (6 cells wide), a big one on the right (20 wide)
    img[5:15, 20] = 205  # with an unknown pillar that is solid
    m = load_map(write_map(tmp_path, img))
    assert not m.start_poses_from_file and len(m.start_poses) == 1
    x, y, yaw = m.start_poses[0]
    assert yaw == 0.0 and m.is_free(x, y)
    row, col = m.cell_of(x, y)
    assert col > 8  # in the larger region
    c = m.clearance_m()
    assert c[row, col] == pytest.approx(c[:, 9:].max())
    assert c[row, col] > c[:, :8].max()


def test_start_poses_are_read(tmp_path):
    m = load_map(write_map(tmp_path, room(), "start_poses:\n  - [1.5, 2.5, 0.5]\n  - [1.55, 2.95, -1]\n"
                                                "name: my room\ndescription: two starts\n"))
    assert m.start_poses == [(1.5, 2.5, 0.5), (1.55, 2.95, -1.0)]
    assert m.name == "my room" and m.description == "two starts"


def test_save_map_round_trip(tmp_path):
    occ = np.zeros((10, 12), dtype=bool)
    occ[0, :] = occ[:, 0] = True
    unk = np.zeros_like(occ)
    unk[9, 11] = True
    y = save_map(tmp_path / "rt.yaml", occ, unk, resolution_m=0.05, origin=(-1.0, -0.5, 0.0),
                 start_poses=[(-0.7, -0.25, 1.0)], name="rt", description="round trip")
    m = load_map(y)
    assert (m.occupied == occ).all() and (m.unknown == unk).all()
    assert (m.origin_x_m, m.origin_y_m, m.resolution_m) == (-1.0, -0.5, 0.05)
    assert m.start_poses == [(-0.7, -0.25, 1.0)] and m.name == "rt"
    assert m.occupancy_int8()[9, 11] == -1 and m.occupancy_int8()[0, 0] == 100 and m.occupancy_int8()[5, 5] == 0


# --- observable mask -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ENVS)
def test_observable_mask_builtin(name):
    from scipy import ndimage

    m = load_map(name)
    masks = [m.observable_mask(p) for p in m.start_poses]
    obs = masks[0]
    assert obs.dtype == bool and obs.shape == (m.height, m.width)
    assert all((mk == obs).all() for mk in masks[1:])  # one region: every start sees the same cells
    assert (obs[m.free]).all()  # every free cell of a built-in is reachable
    assert not (obs & m.unknown).any()
    occ_obs = obs & m.occupied
    near_free = ndimage.binary_dilation(m.free, structure=np.ones((3, 3), bool))
    assert (occ_obs == (m.occupied & near_free)).all()  # exactly the wall cells that bound free space
    assert 0 < occ_obs.sum() < m.occupied.sum()  # the inside of thick walls is not observable


def test_observable_mask_excludes_unreachable_region(tmp_path):
    img = room(12, 20)
    img[:, 10:12] = 0  # a wall splitting the room in two
    m = load_map(write_map(tmp_path, img))
    left = m.observable_mask((1.3, 2.5, 0.0))
    right = m.observable_mask((2.5, 2.5))
    assert left[:, 1:10].any() and not left[:, 12:].any()
    assert right[:, 12:19].any() and not right[:, :10].any()
    assert left[:, 10].any() and not left[:, 11].any()  # the near face of the wall only
    assert (left & m.free).sum() == 9 * 10 and (right & m.free).sum() == 7 * 10
    with pytest.raises(ValueError, match="occupied"):
        m.observable_mask((1.05, 2.05, 0.0))  # the corner cell is wall
    with pytest.raises(ValueError, match="outside"):
        m.observable_mask((-5.0, 0.0, 0.0))


def test_observable_mask_connectivity(tmp_path):
    img = np.full((8, 8), 254, dtype=np.uint8)
    img[0, :] = img[-1, :] = img[:, 0] = img[:, -1] = 0
    img[1:7, 4] = 0
    img[4, 1:7] = 0  # a cross of walls: four rooms ...
    img[4, 4] = 254  # ... whose only link is a free cell that touches each of them diagonally
    m = load_map(write_map(tmp_path, img))
    p = m.cell_center(m.height - 1 - 2, 2)  # in the top-left room (image rows 1..3, cols 1..3)
    assert (m.observable_mask(p) & m.free).sum() == 9
    assert (m.observable_mask(p, connectivity=8) & m.free).sum() == 9 + 6 + 6 + 4 + 1


# --- broken files --------------------------------------------------------------------------------------------
def expect_error(path: Path, *fragments: str):
    with pytest.raises(MapError) as info:
        load_map(path)
    text = str(info.value)
    assert str(path.name) in text, text
    for f in fragments:
        assert f in text, text
    return text


@pytest.mark.parametrize("key", ["image", "resolution", "origin", "occupied_thresh", "free_thresh"])
def test_missing_key(tmp_path, key):
    text = "".join(line + "\n" for line in GOOD_YAML.format(image="m.pgm").splitlines() if not line.startswith(key))
    y = write_map(tmp_path, room(), yaml_text=text)
    expect_error(y, "missing key", key)


def test_missing_image(tmp_path):
    y = tmp_path / "m.yaml"
    y.write_text(GOOD_YAML.format(image="nowhere.pgm"))
    expect_error(y, "image", "nowhere.pgm", "not found")


def test_unreadable_image(tmp_path):
    (tmp_path / "bad.pgm").write_bytes(b"this is no image")
    y = tmp_path / "m.yaml"
    y.write_text(GOOD_YAML.format(image="bad.pgm"))
    expect_error(y, "image", "cannot read")


def test_empty_image(tmp_path):
    (tmp_path / "empty.pgm").write_bytes(b"P5\n0 0\n255\n")
    y = tmp_path / "m.yaml"
    y.write_text(GOOD_YAML.format(image="empty.pgm"))
    expect_error(y, "image")


@pytest.mark.parametrize(
    ("occ", "free", "fragment"),
    [(0.65, 0.7, "free_thresh must be below"), (0.5, 0.5, "free_thresh must be below"), (1.2, 0.2, "occupied_thresh"),
     (0.65, -0.1, "free_thresh"), ("high", 0.2, "occupied_thresh")],
)
def test_bad_thresholds(tmp_path, occ, free, fragment):
    text = GOOD_YAML.format(image="m.pgm").replace("occupied_thresh: 0.65", f"occupied_thresh: {occ}")
    text = text.replace("free_thresh: 0.196", f"free_thresh: {free}")
    expect_error(write_map(tmp_path, room(), yaml_text=text), fragment)


@pytest.mark.parametrize("res", ["0", "-0.05", "abc", ".nan"])
def test_bad_resolution(tmp_path, res):
    text = GOOD_YAML.format(image="m.pgm").replace("resolution: 0.1", f"resolution: {res}")
    expect_error(write_map(tmp_path, room(), yaml_text=text), "resolution")


def test_wrong_size(tmp_path):
    expect_error(write_map(tmp_path, room(12, 10), "width: 10\nheight: 13\n"), "height", "wrong size")
    assert load_map(write_map(tmp_path, room(12, 10), "width: 10\nheight: 12\n")).height == 12


@pytest.mark.parametrize(
    ("extra", "fragments"),
    [
        ("start_poses:\n  - [1.5, 2.5, 0]\n  - [1.05, 2.05, 0]\n", ("start_poses", "[1]", "occupied")),
        ("start_poses:\n  - [0.5, 2.5, 0]\n", ("start_poses", "outside")),
        ("start_poses:\n  - [1.5, 2.5, 0]\n  - [9, 9, 0]\n", ("start_poses", "outside")),
        ("start_poses: [[1.5, 2.5, 0], [1.5]]\n", ("start_poses", "[1]")),
        ("start_poses: 3\n", ("start_poses",)),
    ],
)
def test_bad_start_poses(tmp_path, extra, fragments):
    expect_error(write_map(tmp_path, room(), extra), *fragments)


def test_start_pose_in_unknown_cell(tmp_path):
    img = room()
    img[5, 5] = 205
    y = write_map(tmp_path, img, "start_poses: [[1.55, 2.65, 0]]\n")  # image row 5 = map row 6
    expect_error(y, "start_poses", "unknown")


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("image: m.pgm\nresolution: [0.1\n", "malformed YAML"),
        ("- just\n- a list\n", "mapping"),
        (GOOD_YAML.format(image="m.pgm") + "mode: fancy\n", "mode"),
        (GOOD_YAML.format(image="m.pgm").replace("negate: 0", "negate: 2"), "negate"),
        (GOOD_YAML.format(image="m.pgm").replace("[1.0, 2.0, 0.0]", "[1.0]"), "origin"),
        (GOOD_YAML.format(image="m.pgm") + "width: -3\n", "width"),
    ],
)
def test_malformed_fields(tmp_path, text, fragment):
    expect_error(write_map(tmp_path, room(), yaml_text=text), fragment)


def test_unknown_name_or_path():
    with pytest.raises(MapError, match="no built-in map"):
        load_map("env9")
    with pytest.raises(MapError, match="no such map file"):
        load_map(Path("/nonexistent/map.yaml"))


def test_random_free_pose_is_reachable_roomy_and_seeded(tmp_path):
    img = room(12, 20)
    img[:, 10:12] = 0  # a wall splitting the room in two; the first start is on the left
    path = write_map(tmp_path, img, extra="start_poses:\n  - [1.5, 2.5, 0.0]\n")
    m = load_map(path)
    draws = [m.random_free_pose(np.random.default_rng(s), 0.15) for s in range(200)]
    assert draws[:5] == [m.random_free_pose(np.random.default_rng(s), 0.15) for s in range(5)]
    for x, y, yaw in draws:
        assert m.clearance_at(x, y) >= 0.15 and x < 2.0  # the left room only: the right is unreachable
        assert -np.pi <= yaw <= np.pi
    assert len({(x, y) for x, y, _ in draws}) > 10 and np.ptp([yaw for *_, yaw in draws]) > 5.0
    with pytest.raises(MapError, match="no reachable free cell has 5.0 m of clearance"):
        m.random_free_pose(np.random.default_rng(0), 5.0)
