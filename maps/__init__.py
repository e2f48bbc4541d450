"""Occupancy maps in the ROS ``map_server`` format (a YAML file next to a PGM or PNG image) and the built-in maps.

    from daslam.maps import load_map
    m = load_map("env1")                  # a built-in map (case-insensitive), or any map_server YAML path
    m.solid[row, col]                     # row 0 is the BOTTOM row of the map (the image's last row)
    m.start_poses[0]                      # (x_m, y_m, yaw_rad) in the world frame
    m.observable_mask(m.start_poses[0])   # the cells map completeness is measured against

Standard keys (as ROS reads them): ``image`` (relative paths resolve against the YAML's folder), ``resolution``
(m/cell), ``origin`` ``[x, y, yaw]`` (world position of the bottom-left corner of the bottom-left cell; yaw is
stored but, as in most ROS tools, not applied), ``negate``, ``occupied_thresh``, ``free_thresh`` and optional ``mode``
(``trinary``, the default; ``scale``; ``raw``). A pixel value ``v`` becomes ``p = (255 - v) / 255`` (``v / 255`` with
``negate``); ``p > occupied_thresh`` is occupied, ``p < free_thresh`` free, anything else unknown (so 254 is free,
0 occupied, 205 unknown). In ``raw`` mode ``p = v / 100`` for ``v <= 100`` and larger values are unknown.

The project's own keys, which other tools ignore: ``start_poses`` (a list of ``[x, y, yaw]``, metres and radians in
the world frame), ``name``, ``description`` and ``width``/``height`` (in cells; checked against the image).

Unknown cells are solid to the simulator: :attr:`OccupancyMap.solid` is ``occupied | unknown``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError
from scipy import ndimage

__all__ = [
    "MAPS_DIR",
    "MapError",
    "OccupancyMap",
    "builtin_maps",
    "load_map",
    "save_map",
]

MAPS_DIR = Path(__file__).resolve().parent
"""Folder of the built-in maps (``env1.yaml`` + ``env1.pgm`` ...)."""

FREE_VALUE, UNKNOWN_VALUE, OCCUPIED_VALUE = 254, 205, 0
"""Pixel values :func:`save_map` writes (the values ROS ``map_saver`` writes)."""

_MODES = ("trinary", "scale", "raw")
_REQUIRED = ("image", "resolution", "origin", "occupied_thresh", "free_thresh")
_FOUR = ndimage.generate_binary_structure(2, 1)
_EIGHT = ndimage.generate_binary_structure(2, 2)


class MapError(ValueError):
    """A map file that cannot be used; the message names the file and the field."""


Pose = tuple[float, float, float]


@dataclass(frozen=True, eq=False)
class OccupancyMap:
    """A loaded occupancy map. The boolean arrays are read-only, shaped ``(height, width)``, row 0 at the BOTTOM.

    Cell ``(row, col)`` covers ``x in [origin_x + col*res, origin_x + (col+1)*res)`` and likewise in y.
    """

    name: str
    source: Path
    resolution_m: float
    origin_x_m: float
    origin_y_m: float
    width: int
    height: int
    occupied: np.ndarray
    free: np.ndarray
    unknown: np.ndarray
    start_poses: list[Pose]
    description: str = ""
    origin_yaw_rad: float = 0.0
    start_poses_from_file: bool = field(default=True, repr=False)
    """False when the YAML had no ``start_poses`` and :attr:`start_poses` holds the computed default."""

    # --- geometry --------------------------------------------------------------------------------------------
    @property
    def size_m(self) -> tuple[float, float]:
        """``(width, height)`` of the whole grid in metres."""
        return (self.width * self.resolution_m, self.height * self.resolution_m)

    @property
    def free_area_m2(self) -> float:
        return float(self.free.sum()) * self.resolution_m**2

    def grid_info(self):
        """The grid's placement as the wire type :class:`daslam.shared.messages.GridInfo`."""
        from daslam.shared.messages import GridInfo

        return GridInfo(
            width=self.width,
            height=self.height,
            resolution_m=self.resolution_m,
            origin_x_m=self.origin_x_m,
            origin_y_m=self.origin_y_m,
        )

    def cell_of(self, x, y):
        """``(row, col)`` of the cell holding world point ``(x, y)``; may lie outside the grid (see :meth:`contains`).

        Works on scalars (returns ints) and on arrays (returns int arrays)."""
        col = np.floor((np.asarray(x, dtype=np.float64) - self.origin_x_m) / self.resolution_m).astype(np.int64)
        row = np.floor((np.asarray(y, dtype=np.float64) - self.origin_y_m) / self.resolution_m).astype(np.int64)
        if row.ndim == 0:
            return int(row), int(col)
        return row, col

    def cell_center(self, row, col):
        """World ``(x, y)`` of the centre of cell ``(row, col)`` (scalars or arrays)."""
        x = self.origin_x_m + (np.asarray(col, dtype=np.float64) + 0.5) * self.resolution_m
        y = self.origin_y_m + (np.asarray(row, dtype=np.float64) + 0.5) * self.resolution_m
        if x.ndim == 0:
            return float(x), float(y)
        return x, y

    def in_grid(self, row, col):
        """Whether cell indices lie inside the grid (scalars or arrays)."""
        row, col = np.asarray(row), np.asarray(col)
        inside = (row >= 0) & (row < self.height) & (col >= 0) & (col < self.width)
        return bool(inside) if inside.ndim == 0 else inside

    def contains(self, x, y):
        """Whether world point ``(x, y)`` lies on the grid."""
        return self.in_grid(*self.cell_of(x, y))

    def is_free(self, x: float, y: float) -> bool:
        """Whether world point ``(x, y)`` lies in a free cell (False off the grid)."""
        row, col = self.cell_of(x, y)
        return bool(self.in_grid(row, col) and self.free[row, col])

    # --- derived grids ---------------------------------------------------------------------------------------
    @cached_property
    def solid(self) -> np.ndarray:
        """``occupied | unknown``: what the simulator treats as obstacle."""
        return _readonly(self.occupied | self.unknown)

    @cached_property
    def _clearance(self) -> np.ndarray:
        return _readonly(_clearance(self.solid, self.resolution_m))

    def clearance_m(self) -> np.ndarray:
        """Per cell, the distance in metres from the cell's centre to the nearest solid cell's edge (the
        Euclidean distance transform between cell centres minus half a cell; 0 on solid cells). The grid's border
        counts as solid. Read-only ``(height, width)`` float array, computed once."""
        return self._clearance

    def clearance_at(self, x: float, y: float) -> float:
        """:meth:`clearance_m` at the cell holding ``(x, y)``; 0 off the grid."""
        row, col = self.cell_of(x, y)
        return float(self._clearance[row, col]) if self.in_grid(row, col) else 0.0

    def occupancy_int8(self) -> np.ndarray:
        """The map as ROS ``OccupancyGrid`` data: -1 unknown, 0 free, 100 occupied (row 0 at the bottom)."""
        out = np.full((self.height, self.width), -1, dtype=np.int8)
        out[self.free] = 0
        out[self.occupied] = 100
        return out

    def observable_mask(self, start_pose: Sequence[float], connectivity: int = 4) -> np.ndarray:
        """Cells a robot starting at ``start_pose`` (``x, y[, yaw]``) can observe: the free cells connected to the
        start cell through free cells (``connectivity`` 4 or 8), plus the occupied cells among their 8-neighbours.
        Unknown cells are never observable. Raises :class:`ValueError` if the start is not in a free cell."""
        if connectivity not in (4, 8):
            raise ValueError(f"connectivity must be 4 or 8, got {connectivity}")
        x, y = float(start_pose[0]), float(start_pose[1])
        row, col = self.cell_of(x, y)
        if not self.in_grid(row, col):
            raise ValueError(f"map {self.name}: start ({x:.3f}, {y:.3f}) lies outside the grid")
        if not self.free[row, col]:
            raise ValueError(f"map {self.name}: start ({x:.3f}, {y:.3f}) lies in an {self._kind(row, col)} cell")
        region = _component(self.free, row, col, _FOUR if connectivity == 4 else _EIGHT)
        bound = ndimage.binary_dilation(region, structure=_EIGHT) & self.occupied
        return region | bound

    def random_free_pose(self, rng: np.random.Generator, clearance_m: float) -> Pose:
        """A start pose drawn uniformly from the free cells, reachable from the first start pose, that are at
        least ``clearance_m`` from any solid cell, with a uniform yaw (training's random starts). Raises
        :class:`MapError` if no cell has that much clearance."""
        cells = self._roomy_cells(float(clearance_m))
        if len(cells) == 0:
            raise MapError(f"map {self.name}: no reachable free cell has {clearance_m} m of clearance")
        row, col = cells[int(rng.integers(len(cells)))]
        x, y = self.cell_center(int(row), int(col))
        return (float(x), float(y), float(rng.uniform(-math.pi, math.pi)))

    def _roomy_cells(self, clearance_m: float) -> np.ndarray:
        labels = self.free_component_labels
        row, col = self.cell_of(*self.start_poses[0][:2])
        return np.argwhere((labels == labels[row, col]) & (self.clearance_m() >= clearance_m))

    @cached_property
    def free_component_labels(self) -> np.ndarray:
        """4-connected labels of the free cells (0 elsewhere): two starts with one label observe the same cells."""
        return _readonly(ndimage.label(self.free, structure=_FOUR)[0])

    def _kind(self, row: int, col: int) -> str:
        return "free" if self.free[row, col] else "occupied" if self.occupied[row, col] else "unknown"

    def __repr__(self) -> str:
        w, h = self.size_m
        return (
            f"OccupancyMap(name={self.name!r}, {self.width}x{self.height} cells of {self.resolution_m} m "
            f"= {w:.2f} x {h:.2f} m, origin=({self.origin_x_m}, {self.origin_y_m}), "
            f"{len(self.start_poses)} start poses, source={str(self.source)!r})"
        )


# --- public functions ----------------------------------------------------------------------------------------
def builtin_maps() -> list[str]:
    """Names of the built-in maps (``env1`` ... ``env4``), sorted."""
    return sorted(p.stem for p in MAPS_DIR.glob("*.yaml"))


def load_map(name_or_path: str | Path) -> OccupancyMap:
    """Load a built-in map by name (case-insensitive) or any map_server YAML file. Raises :class:`MapError`."""
    path = _resolve(name_or_path)
    text = _read_text(path)
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise MapError(f"{path}: malformed YAML: {_one_line(exc)}") from None
    if not isinstance(doc, dict):
        raise MapError(f"{path}: must hold a mapping of keys at the top level, got {type(doc).__name__}")
    return _build(path, doc)


def save_map(
    yaml_path: str | Path,
    occupied: np.ndarray,
    unknown: np.ndarray | None = None,
    *,
    resolution_m: float,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    start_poses: Iterable[Sequence[float]] = (),
    name: str | None = None,
    description: str = "",
    header: str = "",
) -> Path:
    """Write a map as ``<yaml_path>`` + a PGM of the same stem (254 free, 0 occupied, 205 unknown).

    ``occupied``/``unknown`` are boolean ``(height, width)`` arrays with row 0 at the bottom; everything else is free.
    ``header`` is written as YAML comment lines at the top. Returns the YAML path."""
    yaml_path = Path(yaml_path)
    occupied = np.asarray(occupied, dtype=bool)
    unknown = np.zeros_like(occupied) if unknown is None else np.asarray(unknown, dtype=bool)
    if occupied.ndim != 2 or occupied.shape != unknown.shape or occupied.size == 0:
        raise ValueError(f"occupied {occupied.shape} and unknown {unknown.shape} must be the same non-empty 2D shape")
    img = np.full(occupied.shape, FREE_VALUE, dtype=np.uint8)
    img[unknown] = UNKNOWN_VALUE
    img[occupied] = OCCUPIED_VALUE
    pgm = yaml_path.with_suffix(".pgm")
    Image.fromarray(np.ascontiguousarray(img[::-1]), mode="L").save(pgm)
    height, width = occupied.shape
    ox, oy, *rest = (float(v) for v in origin)
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    lines += [
        f"image: {pgm.name}",
        f"resolution: {_num(resolution_m)}",
        f"origin: [{_num(ox)}, {_num(oy)}, {_num(rest[0] if rest else 0.0)}]",
        "negate: 0",
        "occupied_thresh: 0.65",
        "free_thresh: 0.196",
        "mode: trinary",
        f"width: {width}  # cells",
        f"height: {height}  # cells",
        f"name: {yaml.safe_dump(name or yaml_path.stem, default_style=None).splitlines()[0]}",
    ]
    if description:
        lines.append("description: >-")
        lines += _wrap(description, 110, "  ")
    poses = [tuple(float(v) for v in p) for p in start_poses]
    if poses:
        lines.append("start_poses:  # [x m, y m, yaw rad] in the world frame")
        lines += [f"  - [{_num(p[0])}, {_num(p[1])}, {_num(p[2] if len(p) > 2 else 0.0)}]" for p in poses]
    yaml_path.write_text("\n".join(lines) + "\n")
    return yaml_path


# --- loading -------------------------------------------------------------------------------------------------
def _resolve(name_or_path: str | Path) -> Path:
    if isinstance(name_or_path, str):
        key = name_or_path.strip().lower()
        if re.fullmatch(r"[a-z0-9_\-]+", key) and (MAPS_DIR / f"{key}.yaml").is_file():
            return MAPS_DIR / f"{key}.yaml"
    path = Path(name_or_path).expanduser()
    if not path.is_file():
        raise MapError(
            f"{name_or_path}: no such map file and no built-in map of that name (built-in: {', '.join(builtin_maps())})"
        )
    return path.resolve()


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"{path}: cannot read the YAML file: {_one_line(exc)}") from None


def _build(path: Path, doc: dict[str, Any]) -> OccupancyMap:
    missing = [k for k in _REQUIRED if k not in doc]
    if missing:
        raise MapError(f"{path}: missing key{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))}")

    resolution = _number(path, doc, "resolution")
    if not resolution > 0.0:
        raise MapError(f"{path}: field 'resolution' must be a positive number of metres per cell, got {resolution}")
    origin = doc["origin"]
    if (
        not isinstance(origin, (list, tuple))
        or len(origin) not in (2, 3)
        or not all(_is_number(v) and math.isfinite(v) for v in origin)
    ):
        raise MapError(f"{path}: field 'origin' must be a list [x, y, yaw] of numbers, got {origin!r}")
    occ_th = _number(path, doc, "occupied_thresh")
    free_th = _number(path, doc, "free_thresh")
    for key, val in (("occupied_thresh", occ_th), ("free_thresh", free_th)):
        if not 0.0 <= val <= 1.0:
            raise MapError(f"{path}: field {key!r} must lie in [0, 1], got {val}")
    if free_th >= occ_th:
        raise MapError(
            f"{path}: fields 'free_thresh' ({free_th}) and 'occupied_thresh' ({occ_th}): free_thresh must be below "
            "occupied_thresh"
        )
    negate = doc.get("negate", 0)
    if negate not in (0, 1) or not isinstance(negate, (int, bool)):
        raise MapError(f"{path}: field 'negate' must be 0 or 1, got {negate!r}")
    mode = doc.get("mode", "trinary")
    if mode not in _MODES:
        raise MapError(f"{path}: field 'mode' must be one of {', '.join(_MODES)}, got {mode!r}")
    name = doc.get("name", path.stem)
    description = doc.get("description", "") or ""
    if not isinstance(name, str) or not name.strip():
        raise MapError(f"{path}: field 'name' must be a non-empty string, got {name!r}")
    if not isinstance(description, str):
        raise MapError(f"{path}: field 'description' must be a string, got {description!r}")

    values = _read_image(path, doc["image"])
    height, width = values.shape
    for key, actual in (("width", width), ("height", height)):
        if key in doc:
            want = doc[key]
            if not isinstance(want, int) or isinstance(want, bool) or want <= 0:
                raise MapError(f"{path}: field {key!r} must be a positive number of cells, got {want!r}")
            if want != actual:
                raise MapError(
                    f"{path}: field {key!r} says {want} cells but image {doc['image']!r} is {width}x{height} "
                    "(wrong size)"
                )

    v = values.astype(np.float32)
    if negate:
        v = 255.0 - v
    if mode == "raw":
        p = np.where(v <= 100.0, v / 100.0, np.nan)
    else:
        p = (255.0 - v) / 255.0
    with np.errstate(invalid="ignore"):
        occupied = p > occ_th
        free = p < free_th
    # image row 0 is the top of the map; ours is the bottom
    occupied = _readonly(np.ascontiguousarray(occupied[::-1]))
    free = _readonly(np.ascontiguousarray(free[::-1]))
    unknown = _readonly(~(occupied | free))

    ox, oy = float(origin[0]), float(origin[1])
    yaw = float(origin[2]) if len(origin) > 2 else 0.0
    common = dict(
        name=name.strip(),
        source=path,
        resolution_m=float(resolution),
        origin_x_m=ox,
        origin_y_m=oy,
        width=width,
        height=height,
        occupied=occupied,
        free=free,
        unknown=unknown,
        description=" ".join(description.split()),
        origin_yaw_rad=yaw,
    )
    poses = _start_poses(path, doc["start_poses"]) if doc.get("start_poses") is not None else []
    if poses:
        m = OccupancyMap(start_poses=poses, **common)
        for i, (x, y, _yaw) in enumerate(poses):
            row, col = m.cell_of(x, y)
            if not m.in_grid(row, col):
                w, h = m.size_m
                raise MapError(
                    f"{path}: field 'start_poses' [{i}] ({x}, {y}) lies outside the map "
                    f"(x {ox:g}..{ox + w:g}, y {oy:g}..{oy + h:g})"
                )
            if not free[row, col]:
                raise MapError(
                    f"{path}: field 'start_poses' [{i}] ({x}, {y}) lies in an {m._kind(row, col)} cell, "
                    "not in free space"
                )
        return m
    if not free.any():
        raise MapError(f"{path}: image {doc['image']!r} has no free cell (check 'negate' and the thresholds)")
    m = OccupancyMap(start_poses=[], start_poses_from_file=False, **common)
    m.start_poses.append(_default_start(m))
    return m


def _read_image(path: Path, image: Any) -> np.ndarray:
    if not isinstance(image, str) or not image.strip():
        raise MapError(f"{path}: field 'image' must be a file name, got {image!r}")
    img_path = Path(image).expanduser()
    if not img_path.is_absolute():
        img_path = path.parent / img_path
    if not img_path.is_file():
        raise MapError(f"{path}: field 'image': file {img_path} not found (missing image)")
    try:
        with Image.open(img_path) as im:
            im.load()
            mode = im.mode
            if mode == "1":
                im = im.convert("L")
                mode = "L"
            elif mode == "P":
                im = im.convert("RGBA")
                mode = "RGBA"
            if mode not in ("L", "LA", "RGB", "RGBA"):
                raise MapError(
                    f"{path}: field 'image': {img_path} has pixel mode {mode}; use an 8-bit grey (PGM P5) or RGB image"
                )
            arr = np.asarray(im)
    except MapError:
        raise
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as exc:
        raise MapError(f"{path}: field 'image': cannot read {img_path}: {_one_line(exc)}") from None
    if arr.ndim == 3:  # as map_server: the mean of the colour channels, alpha ignored
        arr = np.rint(arr[..., : 1 if mode == "LA" else 3].mean(axis=2)).astype(np.uint8)
    if arr.size == 0 or arr.ndim != 2:
        raise MapError(f"{path}: field 'image': {img_path} is empty (wrong size {arr.shape})")
    return arr


def _start_poses(path: Path, raw: Any) -> list[Pose]:
    if not isinstance(raw, list):
        raise MapError(f"{path}: field 'start_poses' must be a list of [x, y, yaw], got {raw!r}")
    poses = []
    for i, p in enumerate(raw):
        if (
            not isinstance(p, (list, tuple))
            or len(p) not in (2, 3)
            or not all(_is_number(v) and math.isfinite(v) for v in p)
        ):
            raise MapError(f"{path}: field 'start_poses' [{i}] must be [x, y, yaw] in metres and radians, got {p!r}")
        poses.append((float(p[0]), float(p[1]), float(p[2]) if len(p) > 2 else 0.0))
    return poses


def _default_start(m: OccupancyMap) -> Pose:
    """The free cell with the most clearance in the largest connected free region, yaw 0."""
    labels, n = ndimage.label(m.free, structure=_FOUR)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    sizes[0] = 0
    region = labels == int(np.argmax(sizes))
    clearance = np.where(region, m.clearance_m(), -1.0)
    row, col = np.unravel_index(int(np.argmax(clearance)), clearance.shape)
    x, y = m.cell_center(row, col)
    return (round(x, 6), round(y, 6), 0.0)


# --- helpers -------------------------------------------------------------------------------------------------
def _clearance(solid: np.ndarray, resolution: float) -> np.ndarray:
    padded = np.pad(~solid, 1, constant_values=False)  # the border is solid
    dist = ndimage.distance_transform_edt(padded)[1:-1, 1:-1]
    return np.maximum(dist - 0.5, 0.0) * resolution * (~solid)


def _component(mask: np.ndarray, row: int, col: int, structure: np.ndarray) -> np.ndarray:
    labels, _ = ndimage.label(mask, structure=structure)
    return labels == labels[row, col]


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(path: Path, doc: dict, key: str) -> float:
    v = doc[key]
    if not _is_number(v) or not math.isfinite(v):
        raise MapError(f"{path}: field {key!r} must be a number, got {v!r}")
    return float(v)


def _num(v: float) -> str:
    return repr(float(v) + 0.0)  # the shortest text that reads back as the same float (and no "-0.0")


def _wrap(text: str, width: int, indent: str) -> list[str]:
    out, line = [], ""
    for word in text.split():
        if line and len(indent) + len(line) + 1 + len(word) > width:
            out.append(indent + line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    if line:
        out.append(indent + line)
    return out


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())
