"""Every Zenoh key expression of the system, in one place.

A *world* is one simulator + one SLAM pair; everything a world says lives under ``daslam/<world>/``.
Services never spell a key themselves: they call these functions, so renaming a topic is a one-line change.
"""

from __future__ import annotations

import re

ROOT = "daslam"
_WORLD_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

# The service names that announce themselves with liveliness tokens.
SIM = "sim"
SLAM = "slam"
ROUTER = "router"
AGENT = "agent"


def check_world(world: str) -> str:
    """Return ``world`` if it is a valid world id (it becomes one chunk of a key expression)."""
    if not _WORLD_ID.match(world):
        raise ValueError(f"world id {world!r} must be 1-64 characters of [A-Za-z0-9_-] (it is a key-expression chunk)")
    return world


def _key(world: str, *chunks: str) -> str:
    return "/".join((ROOT, check_world(world), *chunks))


# --- simulator -----------------------------------------------------------------------------------------------
def sim_frame(world: str) -> str:
    """Sim -> SLAM, agents: one :class:`~daslam.shared.messages.Frame` per control period (scan + odometry)."""
    return _key(world, "sim", "frame")


def sim_cmd(world: str) -> str:
    """Agent -> sim: a :class:`~daslam.shared.messages.Cmd` velocity command."""
    return _key(world, "sim", "cmd")


def sim_reset(world: str) -> str:
    """Queryable of the sim: start an episode (map, start pose, seed, episode id); answers when ready."""
    return _key(world, "sim", "reset")


# --- SLAM ----------------------------------------------------------------------------------------------------
def slam_state(world: str) -> str:
    """SLAM -> agents: one :class:`~daslam.shared.messages.SlamState` per frame."""
    return _key(world, "slam", "state")


def slam_grid(world: str) -> str:
    """SLAM -> agents/viewers: the occupancy grid, rate-limited (may drop)."""
    return _key(world, "slam", "grid")


def slam_reset(world: str) -> str:
    """Queryable of the SLAM: drop graph and grid, anchor a new episode."""
    return _key(world, "slam", "reset")


def slam_grid_query(world: str) -> str:
    """Queryable of the SLAM: the current grid on request."""
    return _key(world, "slam", "grid_now")


# --- liveliness ----------------------------------------------------------------------------------------------
def alive(world: str, service: str) -> str:
    """Liveliness token of ``service`` in ``world`` (the router uses world ``_``)."""
    return _key(world, "alive", service)


def alive_any(world: str = "*") -> str:
    """Liveliness key expression matching every service of ``world`` (or of every world)."""
    return "/".join((ROOT, world, "alive", "*"))


# --- benchmark -----------------------------------------------------------------------------------------------
def bench_ping(name: str) -> str:
    """Ping-pong keys of the transport benchmark (``name`` is ``ping`` or ``pong``)."""
    return "/".join((ROOT, "_bench", name))
