"""Every Rerun entity path daslam logs to, in one place (like ``keys.py`` for Zenoh key expressions).

All of one world's data lives under ``/<world>``: the map view (``/<world>/map/...``: grid, robot poses, scan,
trajectories, pose graph, goals; 3D primitives at z = 0, seen from above) and time series (``/<world>/metrics/...``,
``/<world>/actions/...``). Several worlds of one run (a vectorised environment) so never collide.

Who logs what (service in brackets):

=====================================  ================  ==================================================
path                                   archetype         what
=====================================  ================  ==================================================
``/<w>/map/grid``                      GridMap           occupancy grid of the SLAM, rate-limited [slam]
``/<w>/map/truth/pose``                Arrows3D          ground-truth pose [sim]
``/<w>/map/truth/trajectory``          LineStrips3D      ground-truth trajectory of the episode [sim]
``/<w>/map/scan``                      Points3D          LiDAR hits in the map frame, from the true pose [sim]
``/<w>/map/estimate/pose``             Arrows3D          SLAM pose estimate [slam]
``/<w>/map/estimate/trajectory``       LineStrips3D      SLAM keyframe trajectory (current estimates) [slam]
``/<w>/map/graph/nodes``               Points3D          pose-graph nodes (keyframes) [slam]
``/<w>/map/graph/edges``               LineStrips3D      odometry / scan-matching edges [slam]
``/<w>/map/graph/loops``               LineStrips3D      loop-closure edges [slam]
``/<w>/map/goal``                      Points3D          goals of a planning agent [agent]
``/<w>/metrics/<name>``                Scalars           completeness, entropy, d_opt, keyframes, loop_closures
                                                         [slam]; reward, return [agent]
``/<w>/actions/vw``                    Scalars           commanded (v, w), two series [sim]
``/<w>/actions/index``                 Scalars           discrete action of the policy [agent]
``/<w>/events``                        TextLog           collisions, resets, episode ends
=====================================  ================  ==================================================
"""

from __future__ import annotations

# timelines
SIM_TIME = "sim_time"  # duration, seconds of simulated time, continuous over the episodes of a run
STEP = "step"  # sequence: frames since the first reset of the run, continuous over episodes
EPISODE = "episode"  # sequence: the episode number of the world client

# services (file names: <service>-<world>.rrd)
SIM, SLAM, AGENT = "sim", "slam", "agent"

# names of the time series the services log
COMPLETENESS, ENTROPY, D_OPT = "completeness", "entropy", "d_opt"
KEYFRAMES, LOOP_CLOSURES = "keyframes", "loop_closures"
REWARD, RETURN = "reward", "return"
METRICS = (COMPLETENESS, ENTROPY, D_OPT, KEYFRAMES, LOOP_CLOSURES, REWARD, RETURN)
ACTION_VW, ACTION_V, ACTION_W, ACTION_INDEX = "vw", "v", "w", "index"

TRUTH, ESTIMATE = "truth", "estimate"  # kinds of pose


def root(world: str) -> str:
    return f"/{world}"


def map_root(world: str) -> str:
    return f"/{world}/map"


def grid(world: str) -> str:
    return f"/{world}/map/grid"


def pose(world: str, kind: str) -> str:
    _check_kind(kind)
    return f"/{world}/map/{kind}/pose"


def trajectory(world: str, kind: str) -> str:
    _check_kind(kind)
    return f"/{world}/map/{kind}/trajectory"


def scan(world: str) -> str:
    return f"/{world}/map/scan"


def graph_nodes(world: str) -> str:
    return f"/{world}/map/graph/nodes"


def graph_edges(world: str) -> str:
    return f"/{world}/map/graph/edges"


def graph_loops(world: str) -> str:
    return f"/{world}/map/graph/loops"


def goal(world: str) -> str:
    return f"/{world}/map/goal"


def metrics_root(world: str) -> str:
    return f"/{world}/metrics"


def metric(world: str, name: str) -> str:
    return f"/{world}/metrics/{name}"


def actions_root(world: str) -> str:
    return f"/{world}/actions"


def action(world: str, name: str) -> str:
    return f"/{world}/actions/{name}"


def events(world: str) -> str:
    return f"/{world}/events"


def world_of(path: str) -> str:
    """The world an entity path belongs to (its first part)."""
    return path.strip("/").split("/", 1)[0]


def _check_kind(kind: str) -> None:
    if kind not in (TRUTH, ESTIMATE):
        raise ValueError(f"pose kind must be {TRUTH!r} or {ESTIMATE!r}, not {kind!r}")
