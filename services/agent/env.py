"""The Active-SLAM Gymnasium environment: one world (sim + SLAM) driven in lock-step over Zenoh.

    import gymnasium as gym
    import daslam.agent.env  # registers daslam/ActiveSlam-v0
    env = gym.make("daslam/ActiveSlam-v0", router="tcp/127.0.0.1:7447", world="w0", reward="mc", map="env1")

The services must be running (``daslam up``, or :class:`daslam.launch.Launch`); the env only talks to them. The
Zenoh session opens lazily on the first ``reset`` (never before a fork) unless one is passed in (the vectorised env
shares one session per process, :mod:`daslam.agent.vec_env`).
"""

from __future__ import annotations

import functools
import math

import gymnasium as gym
import numpy as np
import zenoh
from gymnasium import spaces

from daslam.shared import config as config_mod
from daslam.shared import entities as ent
from daslam.shared import recording
from daslam.shared import keys
from daslam.shared import messages as msg
from daslam.shared.config import DaslamConfig
from daslam.shared.transport import ServiceUnavailable, open_session, wait_queryable

from .world_client import WorldClient

ENV_ID = "daslam/ActiveSlam-v0"

ACTIONS: tuple[tuple[float, float], ...] = ((0.5, 0.0), (0.05, 0.3), (0.05, -0.3))
"""The paper's actions as (v m/s, w rad/s): 0 forward, 1 turn left, 2 turn right."""
ACTION_NAMES = ("forward", "left", "right")

BEAM_ANGLES_DEG = (0.0, 45.0, 90.0, -45.0, -90.0)
"""Observed beams, counter-clockwise from the front: beams 0, 45, 90, 315, 270 of the 360-beam scan."""

OBS_SIZE = len(BEAM_ANGLES_DEG) + len(ACTIONS) + 1


@functools.lru_cache(maxsize=16)
def beam_indices(geometry: msg.ScanGeometry) -> np.ndarray:
    """Indices of :data:`BEAM_ANGLES_DEG` in a scan of ``geometry`` (nearest beam, wrapping around; read-only,
    computed once per geometry)."""
    a = np.radians(BEAM_ANGLES_DEG) - geometry.angle_min_rad
    idx = np.rint(a / geometry.angle_increment_rad).astype(np.int64) % geometry.beams
    idx.flags.writeable = False
    return idx


def scan_features(frame: msg.Frame) -> np.ndarray:
    """The 5 observed ranges divided by the max range; no return (inf) and NaN read 1.0; clipped to [0, 1]."""
    r = frame.ranges_array()[beam_indices(frame.geometry)].astype(np.float64) / frame.geometry.range_max_m
    r[~np.isfinite(r)] = 1.0
    return np.clip(r, 0.0, 1.0, out=r)


def ub_reward(d_opt: float, eta: float) -> float:
    """The UB reward term ``1 + tanh(eta / f(Sigma))`` (f = D-optimality); f <= 0 counts as certain, inf as lost."""
    if not d_opt > 0.0:  # also NaN
        return 2.0
    return 1.0 + math.tanh(eta / d_opt)


class EnvError(RuntimeError):
    """Misuse of the env (step before reset, step after a failure); the text says what to do."""


class WatchedWorldClient(WorldClient):
    """A :class:`WorldClient` that also watches its services' liveliness tokens while it waits.

    A SIGKILLed service loses its token within milliseconds: ``gather`` then raises :class:`ServiceUnavailable`
    naming the service at once, instead of waiting out the step deadline (which still bounds a frozen service).
    """

    def __init__(self, session: zenoh.Session, world: str, with_slam: bool = True, timeout_s: float = 10.0):
        super().__init__(session, world, with_slam=with_slam, timeout_s=timeout_s)
        self._grid_querier = session.declare_querier(keys.slam_grid_query(world), timeout=timeout_s) \
            if with_slam else None
        q = self._q
        watched = {keys.alive(world, keys.SIM): keys.SIM, keys.alive(world, keys.SLAM): keys.SLAM}

        def on_token(sample: zenoh.Sample) -> None:  # zenoh thread: only enqueue
            service = watched.get(str(sample.key_expr))
            if service is not None and sample.kind == zenoh.SampleKind.DELETE:
                q.put(("lost", service))

        self._declared.append(session.liveliness().declare_subscriber(keys.alive_any(world), on_token))
        if self._grid_querier is not None:
            self._declared.append(self._grid_querier)

    def query_grid(self) -> msg.Grid:
        """The SLAM's current occupancy grid (``slam/grid_now``), within the deadline."""
        if self._grid_querier is None:
            raise EnvError("this client has no SLAM")
        wait_queryable(self._grid_querier, "slam grid", self.timeout_s)
        for reply in self._grid_querier.get():
            if reply.ok is not None:
                return msg.decode(reply.ok.payload.to_bytes(), msg.Grid)
            raise ServiceUnavailable(f"slam grid of world {self.world} answered with an error: {reply.err.payload}")
        raise ServiceUnavailable(f"slam of world {self.world} did not answer the grid query in {self.timeout_s:.1f} s")


class ActiveSlamEnv(gym.Env):
    """Active SLAM in one simulated world: explore a map with a differential-drive robot while a pose-graph SLAM
    builds the map (DA-SLAM, Alcalde et al., sections IV and V).

    ## Description

    Each step holds one of three velocity commands for one control period (0.1 s of simulated time by default) in the
    world's simulator; the SLAM consumes the resulting scan and odometry, and the env returns once it has the
    simulator's frame and the SLAM's state of that step (lock-step: results depend on the seed only, never on the
    machine's speed).

    ## Action Space

    ``Discrete(3)``:

    | action | meaning    | v (m/s) | w (rad/s) |
    |--------|------------|---------|-----------|
    | 0      | forward    | 0.5     | 0         |
    | 1      | turn left  | 0.05    | +0.3      |
    | 2      | turn right | 0.05    | -0.3      |

    ## Observation Space

    ``Box(shape=(9,), dtype=float32)``:

    | index | observation                                                               | range   |
    |-------|---------------------------------------------------------------------------|---------|
    | 0-4   | LiDAR ranges at 0, +45, +90, -45, -90 deg (beams 0, 45, 90, 315, 270)      | [0, 1]  |
    |       | divided by the max range; no return (inf) reads 1                          |         |
    | 5-7   | the previous action, one-hot (all zeros after a reset)                     | {0, 1}  |
    | 8     | ``mc``: map completeness as a fraction, the deployable one: known / all     | [0, 1]  |
    |       | cells of the SLAM grid (``completeness_literal``, no ground truth)         |         |
    |       | ``ub``: pose entropy (nats) / ``entropy_scale_nats`` (default 20), clipped | [-1, 1] |

    Index 8 is the value of the SLAM state that came with this step's scan, i.e. the result of the previous action.

    ## Rewards

    * ``mc`` (map completeness): ``c_t - c_{t-1}``, with ``c`` the share of the map's *observable* cells (free cells
      reachable from the start and the walls bounding them) that the SLAM grid knows, in percent
      (``100 * SlamState.completeness``). The denominator comes from the ground-truth map: a training-time
      privilege. The policy never sees it (its observation is the literal completeness), so it deploys without it.
    * ``ub`` (uncertainty based): ``1 + tanh(eta / f(Sigma))`` with ``f`` the D-optimality of the newest pose's
      marginal covariance (``SlamState.d_opt``) and ``eta`` configurable (default 1, the paper). With this SLAM
      ``f`` stays around 1e-4..2e-2, so eta = 1 saturates tanh and the reward is a constant 2 per step (a survival
      bonus); ``eta`` = 0.01 keeps it informative. See docs/agents.md.
    * Both: ``collision_reward`` (-100) on the step that collides (instead of the term above).

    ## Starting State

    ``reset`` draws a start pose index (cycled through the map's start poses) and the simulator's seed from
    ``self.np_random``; ``options={"start_index": k}`` or ``{"start_pose": (x, y, yaw)}`` pins the start pose,
    ``{"map": name}`` changes the map. With ``agent.start = "random"`` a reset without those options starts at a
    random reachable free pose with ``agent.random_start_clearance_m`` of clearance and a uniform yaw (the sim
    draws it from the episode's seed, so it is reproducible too).

    ## Episode End

    * Termination: a collision (an obstacle nearer than 0.12 m to the LiDAR).
    * Truncation: ``max_episode_steps`` steps (default 1000, the paper's training episodes).

    ## Info

    ``reward_term`` (the reward before the collision override), ``completeness`` (fraction of observable cells),
    ``completeness_literal``, ``d_opt``, ``entropy``, ``pose`` (SLAM estimate), ``truth_pose``, ``path_length_m``
    (ground truth), ``sim_time_s``, ``steps``, ``collided``, ``keyframes``, ``loop_closures``, ``slam_status``,
    ``world``.

    ## Failures

    A service that dies (its liveliness token vanishes) or stays silent past ``agent.step_timeout_s`` makes ``step``
    raise :class:`~daslam.shared.transport.ServiceUnavailable` naming it. The episode is then over: call ``reset``,
    which waits (with a deadline) for the world's services to be back.

    ## Arguments

    ``router`` Zenoh endpoint (default: the config's), ``world`` world id, ``reward`` "mc" | "ub", ``map`` built-in
    map name or map_server YAML path (on the sim's host), ``seed`` used by the first reset that passes none,
    ``config`` a :class:`DaslamConfig` or YAML path, ``max_episode_steps``, ``eta``, ``session`` a shared Zenoh
    session (not closed by the env), ``render_mode`` None or "rgb_array" (the SLAM grid with the trajectory).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, router: str | None = None, world: str = "w0", reward: str = "mc", map: str = "env1",
                 seed: int | None = None, config: DaslamConfig | str | None = None,
                 max_episode_steps: int | None = None, eta: float | None = None,
                 session: zenoh.Session | None = None, render_mode: str | None = None,
                 client: WorldClient | None = None):
        super().__init__()
        cfg = config if isinstance(config, DaslamConfig) else config_mod.load(config)
        if reward not in ("mc", "ub"):
            raise ValueError(f"reward must be 'mc' or 'ub', got {reward!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.cfg = cfg
        self.router = router or cfg.zenoh.router_endpoint
        self.world = keys.check_world(world)
        self.reward_kind = reward
        self.map_name = str(map)
        self.eta = float(cfg.agent.eta if eta is None else eta)
        self.max_episode_steps = int(max_episode_steps or cfg.agent.max_episode_steps)
        self.render_mode = render_mode
        self._seed = seed
        self._session = session
        self._own_session = False
        self._client = client
        self._need_ready = True
        self._active = False
        self._closed = False

        self.action_space = spaces.Discrete(len(ACTIONS))
        low = np.zeros(OBS_SIZE, dtype=np.float32)
        if reward == "ub":
            low[-1] = -1.0
        self.observation_space = spaces.Box(low=low, high=np.ones(OBS_SIZE, dtype=np.float32), dtype=np.float32)

        # episode state
        self._steps = 0
        self._pending = 0  # the action sent and not yet collected
        self._prev_action = -1
        self._completeness = 0.0
        self._path_m = 0.0
        self._last_xy = (0.0, 0.0)
        self._last_state: msg.SlamState | None = None
        self.last_info: dict = {}  # a copy of the newest info (the vectorised env reuses it after a failure)
        self._trajectory: list[tuple[float, float, float, float]] = []  # (t, x, y, th) of the SLAM estimate
        self._truth_trajectory: list[tuple[float, float, float, float]] = []
        self._rec = recording.open_recorder(cfg, ent.AGENT, self.world)  # a no-op unless cfg.record.enabled

    # --- connection --------------------------------------------------------------------------------------------
    @property
    def client(self) -> WorldClient:
        """The world client, created (and the session opened) on first use."""
        if self._closed:
            raise EnvError("the env is closed")
        if self._client is None:
            if self._session is None:
                self._session = open_session(self.router, lease_ms=self.cfg.zenoh.lease_ms)
                self._own_session = True
            self._client = WatchedWorldClient(self._session, self.world, with_slam=True,
                                              timeout_s=self.cfg.agent.step_timeout_s)
        return self._client

    def _wait_ready(self) -> None:
        client = self.client
        if self._need_ready:
            try:
                client.wait_ready(self.cfg.zenoh.wait_timeout_s)
            except ServiceUnavailable as exc:
                raise ServiceUnavailable(f"world {self.world} at {self.router}: {exc} (are its services up? "
                                         "`daslam up` starts them)") from None
            self._need_ready = False

    # --- observation -------------------------------------------------------------------------------------------
    def _scalar(self, state: msg.SlamState) -> float:
        if self.reward_kind == "mc":
            return float(np.clip(state.completeness_literal, 0.0, 1.0))
        return float(np.clip(state.entropy / self.cfg.agent.entropy_scale_nats, -1.0, 1.0))

    def _obs(self, frame: msg.Frame, state: msg.SlamState) -> np.ndarray:
        obs = np.zeros(OBS_SIZE, dtype=np.float32)
        obs[:5] = scan_features(frame)
        if self._prev_action >= 0:
            obs[5 + self._prev_action] = 1.0
        obs[-1] = self._scalar(state)
        return obs

    def _info(self, frame: msg.Frame, state: msg.SlamState, truth: tuple[float, float, float], **extra) -> dict:
        return {
            "world": self.world,
            "steps": self._steps,
            "sim_time_s": float(frame.sim_time_s),
            "completeness": float(state.completeness),
            "completeness_literal": float(state.completeness_literal),
            "d_opt": float(state.d_opt),
            "entropy": float(state.entropy),
            "pose": (float(state.x_m), float(state.y_m), float(state.theta_rad)),
            "truth_pose": tuple(float(v) for v in truth),
            "path_length_m": float(self._path_m),
            "collided": bool(frame.collided),
            "keyframes": int(state.keyframes),
            "loop_closures": int(state.loop_closures),
            "slam_status": str(state.status),
            **extra,
        }

    # --- gymnasium API -----------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        if seed is None and self._seed is not None and self._np_random is None:
            seed = self._seed
        super().reset(seed=seed)
        options = dict(options or {})
        if "map" in options:
            self.map_name = str(options["map"])
        start_index = int(options.get("start_index", self.np_random.integers(0, 2**31 - 1)))
        sim_seed = int(self.np_random.integers(0, 2**31 - 1))
        start_pose = options.get("start_pose")
        random_clearance = None
        if self.cfg.agent.start == "random" and "start_index" not in options and start_pose is None:
            random_clearance = self.cfg.agent.random_start_clearance_m
        self._active = False
        self._wait_ready()
        try:
            out = self.client.reset(self.map_name, sim_seed, start_index=start_index, start_pose=start_pose,
                                    random_start_clearance_m=random_clearance)
        except ServiceUnavailable:
            self._need_ready = True
            raise
        state = out.state
        x, y, th = out.sim.start_pose
        self._steps, self._prev_action, self._path_m = 0, -1, 0.0
        self._last_xy = (x, y)
        self._completeness = float(state.completeness)
        self._last_state = state
        self._trajectory = [(0.0, state.x_m, state.y_m, state.theta_rad)]
        self._truth_trajectory = [(0.0, x, y, th)]
        self._active = True
        info = self._info(out.frame, state, (x, y, th), start_pose=(float(x), float(y), float(th)),
                          sim_seed=sim_seed, map=self.map_name)
        self.last_info = dict(info)
        return self._obs(out.frame, state), info

    def send(self, action) -> None:
        """First half of :meth:`step`: put the action's command (the vectorised env sends all worlds first)."""
        if not self._active:
            raise EnvError(f"world {self.world}: call reset() before step() (and after an episode ended or failed)")
        a = int(action)
        if not 0 <= a < len(ACTIONS):
            raise ValueError(f"action {action!r} is not in Discrete({len(ACTIONS)})")
        self._pending = a
        try:
            self.client.send(*ACTIONS[a])
        except Exception:
            self._fail()
            raise

    def collect(self) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Second half of :meth:`step`: wait for this step's frame, truth and SLAM state."""
        try:
            out = self.client.gather()
        except Exception:
            self._fail()
            raise
        frame, truth, state = out.frame, out.truth, out.state
        self._steps += 1
        self._prev_action = self._pending
        self._path_m += math.hypot(truth.x_m - self._last_xy[0], truth.y_m - self._last_xy[1])
        self._last_xy = (truth.x_m, truth.y_m)
        self._trajectory.append((frame.sim_time_s, state.x_m, state.y_m, state.theta_rad))
        self._truth_trajectory.append((truth.sim_time_s, truth.x_m, truth.y_m, truth.theta_rad))
        self._last_state = state

        if self.reward_kind == "mc":
            term = 100.0 * (float(state.completeness) - self._completeness)
        else:
            term = ub_reward(float(state.d_opt), self.eta)
        self._completeness = float(state.completeness)
        collided = bool(frame.collided)
        reward = float(self.cfg.agent.collision_reward) if collided else float(term)
        terminated = collided
        truncated = (not terminated) and self._steps >= self.max_episode_steps
        if terminated or truncated:
            self._active = False
        info = self._info(frame, state, (truth.x_m, truth.y_m, truth.theta_rad), reward_term=float(term),
                          action=ACTION_NAMES[self._pending])
        if self._rec.enabled:
            self._rec.set_time(frame.sim_time_s, frame.seq, frame.episode)
            self._rec.action(*ACTIONS[self._pending], index=self._pending)
            self._rec.reward(reward)
            if collided:
                self._rec.event(f"collision at step {self._steps}", "WARN")
        self.last_info = dict(info)
        return self._obs(frame, state), reward, terminated, truncated, info

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.send(action)
        return self.collect()

    def _fail(self) -> None:
        self._active = False
        self._need_ready = True

    # --- extras ------------------------------------------------------------------------------------------------
    def grid(self) -> msg.Grid:
        """The SLAM's current occupancy grid (queried on ``slam/grid_now``)."""
        query = getattr(self.client, "query_grid", None)
        if query is None:
            raise EnvError("grid() needs a client with query_grid() (WatchedWorldClient)")
        return query()

    def trajectories(self) -> tuple[np.ndarray, np.ndarray]:
        """``(estimate, truth)`` of the episode so far, each ``(n, 4)`` rows of (t, x, y, theta)."""
        return np.array(self._trajectory, dtype=np.float64), np.array(self._truth_trajectory, dtype=np.float64)

    def render(self) -> np.ndarray | None:
        """``rgb_array``: the SLAM grid (free white, occupied black, unknown grey), the estimated path in red and the
        true path in blue, north up, one pixel per cell."""
        if self.render_mode != "rgb_array":
            return None
        g = self.grid()
        return render_grid(g, *self.trajectories())

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._rec.close()
        if self._client is not None:
            try:
                self._client.close()
            except zenoh.ZError:
                pass
            self._client = None
        if self._own_session and self._session is not None:
            self._session.close()
        self._session = None


def render_grid(grid: msg.Grid, estimate: np.ndarray | None = None, truth: np.ndarray | None = None) -> np.ndarray:
    """An RGB image (uint8, north up) of ``grid`` with trajectories drawn as pixels (estimate red, truth blue)."""
    cells = grid.cells_array()
    img = np.full(cells.shape + (3,), 205, dtype=np.uint8)
    known = cells >= 0
    shade = (255 - np.clip(cells.astype(np.int16), 0, 100) * 255 // 100).astype(np.uint8)
    img[known] = shade[known][:, None]
    info = grid.info
    for traj, color in ((truth, (0, 0, 255)), (estimate, (255, 0, 0))):
        if traj is None or len(traj) == 0:
            continue
        cols = np.floor((traj[:, 1] - info.origin_x_m) / info.resolution_m).astype(int)
        rows = np.floor((traj[:, 2] - info.origin_y_m) / info.resolution_m).astype(int)
        ok = (rows >= 0) & (rows < info.height) & (cols >= 0) & (cols < info.width)
        img[rows[ok], cols[ok]] = color
    return np.ascontiguousarray(img[::-1])


def register() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent; done on import of this module)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="daslam.agent.env:ActiveSlamEnv", nondeterministic=False)


register()
