"""Every message type on the wire, each with a schema version.

Messages are msgspec structs encoded as MessagePack arrays (``array_like``): field order is the wire format, so a
field is only ever appended, and a change of meaning bumps :data:`SCHEMA`. Numeric arrays travel as little-endian raw
bytes (``float32`` ranges, ``int8`` grids) and decode into read-only numpy views without a copy.

Decoding anything malformed raises :class:`MessageDecodeError` and nothing else.
"""

from __future__ import annotations

from typing import ClassVar, TypeVar

import msgspec
import numpy as np

SCHEMA = 2
"""Version of the wire format; a decoder rejects any other."""


class MessageDecodeError(ValueError):
    """Bytes that are not a valid message of the expected type and schema; the text says what was wrong."""


class Message(msgspec.Struct, array_like=True, frozen=True, kw_only=True):
    """Base of all messages: the first field of every message is its schema version."""

    schema: int = SCHEMA
    KIND: ClassVar[str] = "message"


# --- commands and frames -------------------------------------------------------------------------------------
class Cmd(Message, frozen=True, kw_only=True):
    """A velocity command, held by the sim for one control period. ``seq`` counts steps within ``episode``."""

    KIND: ClassVar[str] = "cmd"
    episode: int
    seq: int
    v_mps: float
    w_radps: float


class ScanGeometry(msgspec.Struct, array_like=True, frozen=True):
    """Beam layout of a planar LiDAR; travels with every scan so one SLAM serves any laser."""

    angle_min_rad: float
    angle_increment_rad: float
    range_min_m: float
    range_max_m: float
    beams: int

    def angles(self) -> np.ndarray:
        return self.angle_min_rad + self.angle_increment_rad * np.arange(self.beams, dtype=np.float64)


class Truth(Message, frozen=True, kw_only=True):
    """Ground-truth pose of the robot after the frame with the same seq (for evaluation and recording only; it rides
    in that :class:`Frame`, and the SLAM never reads it)."""

    KIND: ClassVar[str] = "truth"
    episode: int
    seq: int
    sim_time_s: float
    x_m: float
    y_m: float
    theta_rad: float
    clearance_m: float


class Frame(Message, frozen=True, kw_only=True):
    """One control period of the sim: the scan, the integrated (noisy) wheel odometry and the collision flag.

    ``ranges`` are float32 metres, counter-clockwise from the robot's front; a beam with no return reads ``+inf``.
    ``seq`` equals the seq of the command that produced this frame (0 for the frame of a reset). ``truth`` is the
    ground truth of the same instant, for the agent's evaluation and the recordings: it travels in the frame so a
    lock-step step costs one put fewer (schema 2; schema 1 sent it on its own key). The SLAM ignores it.
    """

    KIND: ClassVar[str] = "frame"
    episode: int
    seq: int
    sim_time_s: float
    odom_x_m: float
    odom_y_m: float
    odom_theta_rad: float
    v_mps: float
    w_radps: float
    collided: bool
    geometry: ScanGeometry
    ranges: bytes
    truth: Truth | None = None

    def ranges_array(self) -> np.ndarray:
        return np.frombuffer(self.ranges, dtype="<f4")

    @property
    def odom(self) -> tuple[float, float, float]:
        return (self.odom_x_m, self.odom_y_m, self.odom_theta_rad)


# --- resets --------------------------------------------------------------------------------------------------
class GridInfo(msgspec.Struct, array_like=True, frozen=True):
    """Placement of a row-major grid: cell (row 0, col 0) is the bottom-left cell whose corner is the origin."""

    width: int
    height: int
    resolution_m: float
    origin_x_m: float
    origin_y_m: float


class SimReset(Message, frozen=True, kw_only=True):
    """Start an episode. ``map`` is a built-in map name or a map_server YAML path on the sim's host.

    ``start_index`` picks one of the map's start poses (cycled); an explicit ``start_pose`` overrides it;
    ``random_start_clearance_m`` (when no ``start_pose``) has the sim draw the start from the map's reachable free
    cells with that much clearance, uniform yaw, from ``seed`` (training's random starts).
    """

    KIND: ClassVar[str] = "sim_reset"
    episode: int
    map: str
    seed: int
    start_index: int = 0
    start_pose: tuple[float, float, float] | None = None
    random_start_clearance_m: float | None = None


class SimResetReply(Message, frozen=True, kw_only=True):
    """Answer of the sim to a reset: the start pose, the map's geometry and its observable cells (packed bits)."""

    KIND: ClassVar[str] = "sim_reset_reply"
    episode: int
    ok: bool
    error: str = ""
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    grid: GridInfo | None = None
    observable: bytes = b""
    geometry: ScanGeometry | None = None
    frame: bytes = b""  # the encoded Frame of the start pose (seq 0)


class SlamReset(Message, frozen=True, kw_only=True):
    """Drop graph and grid; the new episode's map is anchored at ``start_pose`` on the grid ``grid``."""

    KIND: ClassVar[str] = "slam_reset"
    episode: int
    start_pose: tuple[float, float, float]
    grid: GridInfo
    observable: bytes = b""  # packed bits over ``grid``: the cells completeness is measured against
    frame: bytes = b""  # the encoded seq-0 Frame of the sim's reset reply: the first scan of the episode


class SlamResetReply(Message, frozen=True, kw_only=True):
    """Answer of the SLAM to a reset, with the encoded :class:`SlamState` of the first frame (seq 0)."""

    KIND: ClassVar[str] = "slam_reset_reply"
    episode: int
    ok: bool
    error: str = ""
    state: bytes = b""


# --- SLAM outputs --------------------------------------------------------------------------------------------
class SlamState(Message, frozen=True, kw_only=True):
    """SLAM estimate after the frame with the same (episode, seq).

    ``cov`` is the 3x3 marginal covariance of (x, y, theta) row-major; ``d_opt`` = exp(mean(log(eig(cov))));
    ``entropy`` = 0.5 log((2 pi e)^3 det(cov)) in nats; ``completeness`` is known / observable cells and
    ``completeness_literal`` known / all cells (fractions). ``status`` is "ok" or says what the SLAM recovered from.
    """

    KIND: ClassVar[str] = "slam_state"
    episode: int
    seq: int
    sim_time_s: float
    x_m: float
    y_m: float
    theta_rad: float
    cov: tuple[float, float, float, float, float, float, float, float, float]
    d_opt: float
    entropy: float
    completeness: float
    completeness_literal: float
    keyframes: int
    loop_closures: int
    rejected_frames: int = 0
    status: str = "ok"


class Grid(Message, frozen=True, kw_only=True):
    """Occupancy grid: int8 cells, -1 unknown, 0..100 occupancy probability in percent (ROS OccupancyGrid)."""

    KIND: ClassVar[str] = "grid"
    episode: int
    seq: int
    info: GridInfo
    cells: bytes

    def cells_array(self) -> np.ndarray:
        return np.frombuffer(self.cells, dtype=np.int8).reshape(self.info.height, self.info.width)


# --- codec ---------------------------------------------------------------------------------------------------
M = TypeVar("M", bound=Message)
_encoder = msgspec.msgpack.Encoder()
_decoders: dict[type, msgspec.msgpack.Decoder] = {}


def encode(msg: Message) -> bytes:
    """Encode a message to bytes."""
    return _encoder.encode(msg)


def decode(data: bytes | bytearray | memoryview, kind: type[M]) -> M:
    """Decode ``data`` as a ``kind`` message; raises :class:`MessageDecodeError` naming what was wrong."""
    decoder = _decoders.get(kind)
    if decoder is None:
        decoder = _decoders[kind] = msgspec.msgpack.Decoder(kind)
    try:
        msg = decoder.decode(data)
    except msgspec.ValidationError as exc:
        schema = _peek_schema(data)
        if schema is not None and schema != SCHEMA:
            raise MessageDecodeError(f"{kind.KIND}: schema version {schema}, this build speaks {SCHEMA}") from None
        raise MessageDecodeError(f"{kind.KIND}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise MessageDecodeError(f"{kind.KIND}: not MessagePack ({exc}; {len(data)} bytes)") from None
    if msg.schema != SCHEMA:
        raise MessageDecodeError(f"{kind.KIND}: schema version {msg.schema}, this build speaks {SCHEMA}")
    _check_arrays(msg)
    return msg


def _peek_schema(data) -> int | None:
    try:
        head = msgspec.msgpack.decode(data)
    except msgspec.DecodeError:
        return None
    return head[0] if isinstance(head, list) and head and isinstance(head[0], int) else None


def _check_arrays(msg: Message) -> None:
    """Buffers must match the sizes their headers declare."""
    if isinstance(msg, Frame):
        n = msg.geometry.beams
        if len(msg.ranges) != 4 * n:
            raise MessageDecodeError(f"frame: {len(msg.ranges)} bytes of ranges for {n} declared beams (need {4 * n})")
    elif isinstance(msg, Grid):
        need = msg.info.width * msg.info.height
        if len(msg.cells) != need:
            raise MessageDecodeError(
                f"grid: {len(msg.cells)} cells for {msg.info.width}x{msg.info.height} declared (need {need})"
            )


def f32_bytes(a: np.ndarray) -> bytes:
    """Little-endian float32 bytes of ``a`` (no copy when it already is)."""
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


def pack_mask(mask: np.ndarray) -> bytes:
    """Pack a boolean grid into bits (40k cells -> 5 kB)."""
    return np.packbits(np.asarray(mask, dtype=bool).ravel()).tobytes()


def unpack_mask(data: bytes, info: GridInfo) -> np.ndarray:
    n = info.width * info.height
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8), count=n)
    if bits.size != n:
        raise MessageDecodeError(f"mask: {len(data)} bytes cannot hold {info.width}x{info.height} cells")
    return bits.astype(bool).reshape(info.height, info.width)
