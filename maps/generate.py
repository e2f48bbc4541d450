"""Build the four environments of the paper (Section V.A) from the layouts below and write them as map_server files.

    python -m daslam.maps.generate            # rewrite maps/env*.yaml + .pgm and the previews in docs/img/
    python -m daslam.maps.generate --check    # exit 1 if the files on disk differ from what the layouts give

Fig. 2 of the paper is not preserved, so the layouts are designed from its text: Env-1 "a maze with several obstacles
and high symmetry", Env-2 "a simple maze", Env-3 and Env-4 "a more complex topology ... very symmetrical, including
consecutive turnarounds and dead-ends", Env-4 such that "the robot tends to involuntarily close loops when entering and
leaving rooms", with the outer sizes the paper gives (height = extent along y, width = along x).

Every layout is a list of solid rectangles in metres, in the map's own frame: (0, 0) is the outer bottom-left corner
of the outer wall, x to the right, y up; the map's origin is (0, 0), so world coordinates are layout coordinates.
Helpers keep the lists readable: ``hwall(y, x0, x1)`` is a wall whose centre line is ``y`` and whose faces end at
``x0`` and ``x1``; ``vwall(x, y0, y1)`` likewise; ``doors`` cut clear openings out of a wall; ``box`` is any
rectangle; ``mirror_x`` / ``mirror_y`` reflect shapes for symmetric layouts. A cell of the 0.05 m grid is a wall when
its centre lies inside a rectangle. Rules every layout keeps (tests/test_maps.py checks them): walls 0.10 m thick,
every passage at least 0.8 m clear, one connected free region, start poses with at least 0.35 m clearance.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy import ndimage

from daslam.maps import MAPS_DIR, OccupancyMap, load_map, save_map

RESOLUTION_M = 0.05
WALL_M = 0.10
"""Thickness of every wall, outer and inner (2 cells)."""

Rect = tuple[float, float, float, float]  # x0, y0, x1, y1 (metres)
PI, HALF_PI = math.pi, math.pi / 2


# --- layout helpers ----------------------------------------------------------------------------------------
def box(x0: float, y0: float, x1: float, y1: float) -> list[Rect]:
    """A solid rectangle from corner (x0, y0) to corner (x1, y1)."""
    return [(min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1))]


def _cut(a: float, b: float, doors: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    pieces, start = [], a
    for d0, d1 in sorted(doors):
        if not a < d0 < d1 < b:
            raise ValueError(f"door ({d0}, {d1}) does not lie inside the wall ({a}, {b})")
        pieces.append((start, d0))
        start = d1
    pieces.append((start, b))
    return [(p, q) for p, q in pieces if q > p]


def hwall(y: float, x0: float, x1: float, doors: Sequence[tuple[float, float]] = ()) -> list[Rect]:
    """A horizontal wall: centre line ``y``, faces ending at ``x0`` and ``x1``, with clear openings ``doors``
    (``(xa, xb)`` pairs)."""
    return [(a, y - WALL_M / 2, b, y + WALL_M / 2) for a, b in _cut(x0, x1, doors)]


def vwall(x: float, y0: float, y1: float, doors: Sequence[tuple[float, float]] = ()) -> list[Rect]:
    """A vertical wall: centre line ``x``, faces ending at ``y0`` and ``y1``, with clear openings ``doors``."""
    return [(x - WALL_M / 2, a, x + WALL_M / 2, b) for a, b in _cut(y0, y1, doors)]


def mirror_x(rects: Iterable[Rect], width: float) -> list[Rect]:
    """Reflect rectangles about the vertical line ``x = width / 2``."""
    return [(width - x1, y0, width - x0, y1) for x0, y0, x1, y1 in rects]


def mirror_y(rects: Iterable[Rect], height: float) -> list[Rect]:
    """Reflect rectangles about the horizontal line ``y = height / 2``."""
    return [(x0, height - y1, x1, height - y0) for x0, y0, x1, y1 in rects]


def outer_walls(width: float, height: float) -> list[Rect]:
    t = WALL_M
    return (
        box(0, 0, width, t) + box(0, height - t, width, height) + box(0, 0, t, height) + box(width - t, 0, width, height)
    )


@dataclass(frozen=True)
class Layout:
    name: str
    width_m: float  # along x
    height_m: float  # along y
    walls: list[Rect]  # inner walls and obstacles; the outer walls are added
    start_poses: list[tuple[float, float, float]]
    description: str
    sketch: str = field(default="", repr=False)  # ASCII picture for the YAML header

    def rects(self) -> list[Rect]:
        return outer_walls(self.width_m, self.height_m) + self.walls


# --- Env-1 (training): 5.0 m wide x 5.6 m high. A maze of obstacles with four-fold symmetry -------------------
# One quarter (bottom-left) is written out and mirrored about x = 2.5 and y = 2.8: a stub from the middle of each
# outer wall, a central block, and an L-shaped obstacle in each quarter. Every obstacle can be circled (many small
# loops), all passages are 0.9-1.1 m clear.
_E1_W, _E1_H = 5.0, 5.6
_E1_QUARTER = (
    vwall(2.5, 0.0, 1.2)  # stub up from the bottom wall, on the axis of symmetry
    + hwall(2.8, 0.0, 1.0)  # stub in from the left wall, on the axis of symmetry
    + box(1.9, 2.3, 2.5, 2.8)  # a quarter of the central 1.2 m x 1.0 m block
    + vwall(1.05, 1.05, 1.8)  # the L obstacle: its upright ...
    + hwall(1.1, 1.0, 1.55)  # ... and its foot
)
_E1_HALF = _E1_QUARTER + mirror_x(_E1_QUARTER, _E1_W)
ENV1 = Layout(
    name="env1",
    width_m=_E1_W,
    height_m=_E1_H,
    walls=_E1_HALF + mirror_y(_E1_HALF, _E1_H),
    start_poses=[
        (0.55, 0.55, 0.0),
        (4.45, 0.55, PI),
        (0.55, 5.05, 0.0),
        (4.45, 5.05, PI),
        (2.5, 1.75, 0.0),
        (2.5, 3.85, PI),
    ],
    description=(
        "Env-1 of the paper (training): 5.0 m wide x 5.6 m high, a maze of obstacles with four-fold symmetry: a "
        "stub from the middle of each outer wall, a central block and an L-shaped obstacle in each quarter."
    ),
)

# --- Env-2: 7.5 m x 7.5 m, a simple maze on a 5 x 5 lattice of 1.4 m cells ----------------------------------
# Lattice lines (wall centre lines) at 0.05, 1.5, 3.0, 4.5, 6.0, 7.45 m in x and y.
_E2_SKETCH = """\
+--+--+--+--+--+
|     |        |
+  +  +  +--+  +
|  |     |     |
+  +--+--+  +--+
|  |        |  |
+  +  +--+--+  +
|     |        |
+--+  +  +--+  +
|        |     |
+--+--+--+--+--+"""
ENV2 = Layout(
    name="env2",
    width_m=7.5,
    height_m=7.5,
    walls=(
        hwall(1.5, 0.0, 1.55)
        + hwall(1.5, 4.45, 6.05)
        + hwall(3.0, 2.95, 6.05)
        + hwall(4.5, 1.45, 4.55)
        + hwall(4.5, 5.95, 7.5)
        + hwall(6.0, 4.45, 6.05)
        + vwall(1.5, 2.95, 6.05)
        + vwall(3.0, 1.45, 3.05)
        + vwall(3.0, 5.95, 7.5)
        + vwall(4.5, 0.0, 1.55)
        + vwall(4.5, 4.45, 6.05)
        + vwall(6.0, 2.95, 4.55)
    ),
    start_poses=[
        (0.775, 0.775, 0.0),
        (6.725, 6.725, PI),
        (3.75, 3.75, 0.0),
        (0.775, 6.725, -HALF_PI),
        (6.725, 0.775, HALF_PI),
    ],
    description="Env-2 of the paper: 7.5 m x 7.5 m, a simple maze on a 5 x 5 lattice of 1.4 m wide cells.",
    sketch=_E2_SKETCH,
)

# --- Env-3: 8.9 m wide x 10.2 m high; mirror-symmetric about x = 4.45 ---------------------------------------
# Lattice of 8 x 9 cells about 1.0 m clear: wall centre lines at x = 0.05 + 1.1 k and
# y = 0.05, 1.2, 2.3, 3.4, 4.5, 5.7, 6.8, 7.9, 9.0, 10.15. Bottom half: a serpentine on each side (three
# turnarounds), joined by the bottom corridor whose outer ends are dead ends; middle: a corridor across the map;
# top half: a second serpentine on each side, joined at the top, with a dead end down the middle on each side.
# So two loops (left serpentine - bottom - right serpentine - middle; likewise through the top), four dead ends.
_E3_W, _E3_H = 8.9, 10.2
_E3_SKETCH = """\
+--+--+--+--+--+--+--+--+
|     |           |     |
+  +  +  +  +  +  +  +  +
|  |  |  |  |  |  |  |  |
+  +  +  +  +  +  +  +  +
|  |  |  |  |  |  |  |  |
+  +  +  +  +  +  +  +  +
|  |     |  |  |     |  |
+  +--+--+--+--+--+--+  +
|                       |
+  +--+--+--+--+--+--+  +
|           |           |
+--+--+--+  +  +--+--+--+
|           |           |
+  +--+--+--+--+--+--+  +
|           |           |
+--+--+--+  +  +--+--+--+
|                       |
+--+--+--+--+--+--+--+--+"""
_E3_LEFT = (
    # bottom serpentine (left half)
    hwall(1.2, 0.0, 3.4)
    + hwall(2.3, 1.1, 4.45)
    + hwall(3.4, 0.0, 3.4)
    + hwall(4.5, 1.1, 4.45)
    # top serpentine (left half)
    + hwall(5.7, 1.1, 4.45)
    + vwall(1.15, 5.65, 9.05)
    + vwall(2.25, 6.75, _E3_H)
    + vwall(3.35, 5.65, 9.05)
)
_E3_AXIS = vwall(4.45, 1.15, 4.55) + vwall(4.45, 5.65, 9.05)  # on the axis of symmetry
ENV3 = Layout(
    name="env3",
    width_m=_E3_W,
    height_m=_E3_H,
    walls=_E3_LEFT + mirror_x(_E3_LEFT, _E3_W) + _E3_AXIS,
    start_poses=[
        (4.45, 5.1, 0.0),
        (4.45, 0.625, PI),
        (4.45, 9.575, PI),
        (0.6, 2.85, 0.0),
        (8.3, 2.85, PI),
        (0.6, 7.35, -HALF_PI),
    ],
    description=(
        "Env-3 of the paper: 8.9 m wide x 10.2 m high, mirror-symmetric, 1.0 m corridors: two serpentines per side "
        "(consecutive turnarounds), four dead ends and two loops through the middle corridor."
    ),
    sketch=_E3_SKETCH,
)

# --- Env-4: 5.8 m wide x 8.8 m high; rooms on both sides of a central corridor ------------------------------
# A 1.0 m corridor (x 2.4..3.4) runs the full height. Three rooms (2.2 m x 2.8 m) on each side, each with a door
# to the corridor and doors to the neighbouring room, so entering one room and leaving by another closes a loop;
# the middle rooms hold a table. Symmetric about x = 2.9 and y = 4.4.
_E4_W, _E4_H = 5.8, 8.8
_E4_LEFT = (
    vwall(2.35, 0.0, _E4_H, doors=[(1.0, 1.9), (3.95, 4.85), (6.9, 7.8)])  # corridor wall with a door per room
    + hwall(2.95, 0.0, 2.4, doors=[(0.5, 1.4)])  # between the lower and the middle room
    + hwall(5.85, 0.0, 2.4, doors=[(0.5, 1.4)])  # between the middle and the upper room
    + box(1.0, 4.1, 1.4, 4.7)  # a table in the middle room
)
ENV4 = Layout(
    name="env4",
    width_m=_E4_W,
    height_m=_E4_H,
    walls=_E4_LEFT + mirror_x(_E4_LEFT, _E4_W),
    start_poses=[
        (2.9, 0.6, HALF_PI),
        (2.9, 8.2, -HALF_PI),
        (2.9, 4.4, HALF_PI),
        (1.2, 1.5, 0.0),
        (4.6, 7.3, PI),
    ],
    description=(
        "Env-4 of the paper: 5.8 m wide x 8.8 m high, a 1.0 m corridor with three rooms on each side; every room "
        "has a door to the corridor and doors to its neighbour, so entering and leaving rooms closes loops."
    ),
)

LAYOUTS: dict[str, Layout] = {lay.name: lay for lay in (ENV1, ENV2, ENV3, ENV4)}


# --- rasterising and writing -------------------------------------------------------------------------------
def rasterize(layout: Layout, resolution: float = RESOLUTION_M) -> np.ndarray:
    """Occupied cells ``(height, width)``, row 0 at the bottom: a cell is a wall when its centre lies in a rectangle."""
    width = round(layout.width_m / resolution)
    height = round(layout.height_m / resolution)
    if not (math.isclose(width * resolution, layout.width_m) and math.isclose(height * resolution, layout.height_m)):
        raise ValueError(f"{layout.name}: size {layout.width_m} x {layout.height_m} m is not a whole number of cells")
    xs = (np.arange(width) + 0.5) * resolution
    ys = (np.arange(height) + 0.5) * resolution
    occ = np.zeros((height, width), dtype=bool)
    for x0, y0, x1, y1 in layout.rects():
        cols = (xs > x0) & (xs < x1)
        rows = (ys > y0) & (ys < y1)
        occ |= rows[:, None] & cols[None, :]
    return occ


def write_layout(layout: Layout, folder: Path = MAPS_DIR) -> Path:
    occ = rasterize(layout)
    header = [
        f"{layout.name}: generated by `python -m daslam.maps.generate` from maps/generate.py; edit the layout there.",
        f"{layout.width_m:g} m wide (x) x {layout.height_m:g} m high (y), {RESOLUTION_M} m cells, origin at the "
        "outer bottom-left corner.",
    ]
    if layout.sketch:
        header += ["", *layout.sketch.splitlines()]
    return save_map(
        Path(folder) / f"{layout.name}.yaml",
        occ,
        resolution_m=RESOLUTION_M,
        origin=(0.0, 0.0, 0.0),
        start_poses=layout.start_poses,
        name=layout.name,
        description=layout.description,
        header="\n".join(header),
    )


# --- measuring ---------------------------------------------------------------------------------------------
def disc_footprint(diameter_m: float, resolution: float) -> np.ndarray:
    """Cells whose centres lie inside a disc of ``diameter_m`` centred on the middle of an n x n window."""
    n = max(1, round(diameter_m / resolution))
    c = (np.arange(n) + 0.5) - n / 2
    return (c[:, None] ** 2 + c[None, :] ** 2) <= (n / 2) ** 2


def disc_passage(free: np.ndarray, footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Morphological opening of ``free`` by ``footprint``, written out so that even sizes are exact.

    Returns ``(placements, covered)``: ``placements[r, c]`` is True when the footprint with its window's corner at
    cell ``(r, c)`` lies entirely in free cells; ``covered`` is the union of all such placed footprints."""
    n, m = footprint.shape
    h, w = free.shape
    if h < n or w < m:
        return np.zeros((0, 0), dtype=bool), np.zeros_like(free)
    ph, pw = h - n + 1, w - m + 1
    offsets = np.argwhere(footprint)
    place = np.ones((ph, pw), dtype=bool)
    for i, j in offsets:
        place &= free[i : i + ph, j : j + pw]
    covered = np.zeros_like(free)
    for i, j in offsets:
        covered[i : i + ph, j : j + pw] |= place
    return place, covered


@dataclass
class Report:
    name: str
    width_m: float
    height_m: float
    cells: tuple[int, int]
    free_area_m2: float
    free_components: int
    starts: int
    min_start_clearance_m: float
    observable_cells: int
    disc_components: int  # 4-connected components of the 0.8 m disc's placements (1 = it reaches everywhere)
    disc_coverage: float  # share of reachable free cells the 0.8 m disc covers
    largest_uncovered_m2: float  # largest connected patch of reachable free cells the disc cannot touch

    def row(self) -> str:
        return (
            f"| {self.name} | {self.width_m:.2f} x {self.height_m:.2f} | {self.cells[1]} x {self.cells[0]} | "
            f"{self.free_area_m2:.2f} | {self.starts} | {self.min_start_clearance_m:.3f} | "
            f"{100 * self.disc_coverage:.1f} | {self.largest_uncovered_m2:.3f} |"
        )


def measure(m: OccupancyMap, corridor_m: float = 0.8) -> Report:
    """Sizes and the corridor rule: where a disc of ``corridor_m`` diameter (cells sampled at their centres) can go."""
    _, n_free = ndimage.label(m.free)
    reach = m.observable_mask(m.start_poses[0]) & m.free
    place, covered = disc_passage(reach, disc_footprint(corridor_m, m.resolution_m))
    _, n_place = ndimage.label(place)
    uncovered = reach & ~covered
    lab, n_unc = ndimage.label(uncovered, structure=np.ones((3, 3), dtype=bool))
    largest = int(np.bincount(lab.ravel())[1:].max()) if n_unc else 0
    clear = [m.clearance_at(x, y) for x, y, _ in m.start_poses]
    w, h = m.size_m
    return Report(
        name=m.name,
        width_m=w,
        height_m=h,
        cells=(m.height, m.width),
        free_area_m2=m.free_area_m2,
        free_components=int(n_free),
        starts=len(m.start_poses),
        min_start_clearance_m=min(clear),
        observable_cells=int(m.observable_mask(m.start_poses[0]).sum()),
        disc_components=int(n_place),
        disc_coverage=float(covered[reach].mean()) if reach.any() else 0.0,
        largest_uncovered_m2=largest * m.resolution_m**2,
    )


def widest_disc_m(m: OccupancyMap, start_m: float = 0.5, step_m: float | None = None) -> float:
    """The largest disc diameter (in whole cells) whose placements still form one connected piece: the width of
    the map's narrowest passage, to within a cell."""
    step = step_m or m.resolution_m
    reach = m.observable_mask(m.start_poses[0]) & m.free
    d, best = start_m, 0.0
    while True:
        place, _ = disc_passage(reach, disc_footprint(d, m.resolution_m))
        if not place.any() or ndimage.label(place)[1] != 1:
            return best
        best, d = d, round(d + step, 9)


# --- previews ----------------------------------------------------------------------------------------------
def write_preview(m: OccupancyMap, png: Path, crop_unknown: bool = True) -> Path:
    """A PNG of the map: free white, occupied black, unknown grey, start poses as numbered arrows, axes in metres."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    img = np.where(m.occupied, 2, np.where(m.unknown, 1, 0))
    rows, cols = np.nonzero(~m.unknown)
    r0, r1, c0, c1 = 0, m.height, 0, m.width
    if crop_unknown and rows.size:
        pad = 10
        r0, r1 = max(0, rows.min() - pad), min(m.height, rows.max() + 1 + pad)
        c0, c1 = max(0, cols.min() - pad), min(m.width, cols.max() + 1 + pad)
    res = m.resolution_m
    extent = (m.origin_x_m + c0 * res, m.origin_x_m + c1 * res, m.origin_y_m + r0 * res, m.origin_y_m + r1 * res)
    span_w, span_h = extent[1] - extent[0], extent[3] - extent[2]
    scale = 5.2 / max(span_w, span_h)
    fig, ax = plt.subplots(figsize=(span_w * scale + 1.2, span_h * scale + 0.9), dpi=100)
    ax.imshow(
        img[r0:r1, c0:c1],
        origin="lower",
        extent=extent,
        cmap=ListedColormap(["#ffffff", "#b0b0b0", "#202020"]),
        vmin=0,
        vmax=2,
        interpolation="nearest",
    )
    arrow = 0.35
    for i, (x, y, yaw) in enumerate(m.start_poses):
        ax.annotate(
            "",
            xy=(x + arrow * math.cos(yaw), y + arrow * math.sin(yaw)),
            xytext=(x, y),
            arrowprops=dict(arrowstyle="-|>", color="#d62728", lw=1.8),
        )
        ax.plot([x], [y], "o", color="#d62728", ms=4)
        ax.text(x - 0.2 * math.cos(yaw), y - 0.2 * math.sin(yaw), str(i), color="#1f4e9e", fontsize=8,
                ha="center", va="center", fontweight="bold")
    # a 1 m scale bar in the bottom-left corner of the frame
    bx, by = extent[0] + 0.2, extent[2] - 0.02 * span_h
    ax.plot([bx, bx + 1.0], [by, by], color="#1f77b4", lw=3, solid_capstyle="butt", clip_on=False)
    ax.text(bx + 0.5, by - 0.015 * span_h, "1 m", color="#1f77b4", ha="center", va="top", fontsize=8)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2] - 0.07 * span_h, extent[3])
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    w, h = m.size_m
    ax.set_title(f"{m.name}: {w:.2f} m x {h:.2f} m ({m.width} x {m.height} cells of {res} m)", fontsize=9)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return png


# --- command line ------------------------------------------------------------------------------------------
def _same_files(layout: Layout, folder: Path) -> bool:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        new = write_layout(layout, Path(tmp))
        ok = True
        for suffix in (".yaml", ".pgm"):
            old = folder / f"{layout.name}{suffix}"
            ok &= old.is_file() and old.read_bytes() == new.with_suffix(suffix).read_bytes()
        return ok


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m daslam.maps.generate", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=MAPS_DIR, help="folder for the YAML + PGM files")
    parser.add_argument("--previews", type=Path, default=MAPS_DIR.parent / "docs" / "img",
                        help="folder for the PNG previews")
    parser.add_argument("--no-previews", action="store_true", help="write the map files only")
    parser.add_argument("--sandbox", type=Path,
                        default=MAPS_DIR.parent.parent / "shared" / "data" / "maps" / "tb3_sandbox.yaml",
                        help="an extra map to preview (skipped when absent)")
    parser.add_argument("--check", action="store_true", help="only compare the files on disk with the layouts")
    args = parser.parse_args(argv)
    if args.check:
        stale = [name for name, lay in LAYOUTS.items() if not _same_files(lay, args.out)]
        for name in stale:
            print(f"{name}: files in {args.out} differ from the layout; run python -m daslam.maps.generate")
        return 1 if stale else 0
    print("| map | size (m) | cells | free area (m^2) | starts | min start clearance (m) | 0.8 m disc coverage (%) "
          "| largest uncovered patch (m^2) | narrowest passage (m) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for lay in LAYOUTS.values():
        path = write_layout(lay, args.out)
        m = load_map(path)
        print(measure(m).row(), f"{widest_disc_m(m):.2f} |")
        if not args.no_previews:
            write_preview(m, args.previews / f"map_{lay.name}.png")
    if not args.no_previews and args.sandbox.is_file():
        m = load_map(args.sandbox)
        write_preview(m, args.previews / f"map_{m.name}.png")
        print(f"| {m.name} | {m.size_m[0]:.2f} x {m.size_m[1]:.2f} | {m.width} x {m.height} | "
              f"{m.free_area_m2:.2f} | {len(m.start_poses)} (default) | {m.clearance_at(*m.start_poses[0][:2]):.3f} "
              "| - | - | - |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
