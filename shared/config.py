"""The one typed configuration of daslam.

Precedence, lowest first: the defaults here, a YAML file (``--config FILE``), environment variables
(``DASLAM_<SECTION>__<FIELD>``, e.g. ``DASLAM_SIM__CONTROL_PERIOD_S=0.05``), then CLI flags. Every run writes the
resolved config into its run folder (:func:`write_resolved`). Units are in the names (``_s``, ``_m``, ``_rad``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class ZenohConfig(Section):
    router_endpoint: str = Field(DEFAULT_ROUTER, description="Endpoint the router listens on and clients connect to")
    lease_ms: int = Field(2000, ge=500, description="Link lease: a frozen peer is declared dead after this long")
    wait_timeout_s: float = Field(20.0, gt=0, description="Deadline for readiness (liveliness tokens, first reply)")


class RobotConfig(Section):
    """TurtleBot3-Burger-like differential drive."""

    wheel_radius_m: float = 0.033
    track_width_m: float = 0.160
    footprint_radius_m: float = 0.105
    max_v_mps: float = Field(0.5, gt=0, description="Speed limit; admits the paper's 0.5 m/s (a real Burger: 0.22)")
    max_w_radps: float = Field(2.84, gt=0)


class LidarConfig(Section):
    beams: int = Field(360, ge=4)
    range_min_m: float = Field(0.12, ge=0)
    range_max_m: float = Field(3.5, gt=0)
    range_noise_sd_m: float = Field(0.01, ge=0, description="Gaussian range noise (LDS-01: about 1 cm)")


class OdomConfig(Section):
    """Noise of integrated wheel odometry, proportional to motion: variances grow linearly with distance driven
    and angle turned, independent of the control period (after L metres the distance error has sd k * sqrt(L))."""

    trans_sd_m_per_sqrt_m: float = Field(0.02, ge=0, description="Distance error sd per sqrt(metre driven)")
    heading_sd_rad_per_sqrt_m: float = Field(0.02, ge=0, description="Heading error sd per sqrt(metre driven)")
    heading_sd_rad_per_sqrt_rad: float = Field(0.05, ge=0, description="Heading error sd per sqrt(radian turned)")


class SimConfig(Section):
    control_period_s: float = Field(0.1, gt=0, description="Simulated time one command is held (paper: 10 Hz)")
    substep_s: float = Field(0.05, gt=0, description="Collision-check sub-step of the kinematic base")
    collision_distance_m: float = Field(0.12, gt=0, description="Collision when an obstacle is closer to the LiDAR")
    mode: Literal["lockstep", "free"] = "lockstep"
    real_time_factor: float = Field(1.0, gt=0, description="Free-running mode: simulated seconds per wall second")
    robot: RobotConfig = RobotConfig()
    lidar: LidarConfig = LidarConfig()
    odom: OdomConfig = OdomConfig()


class SlamConfig(Section):
    """SLAM settings (services/slam, docs/slam.md). One configuration for every log and world: no per-dataset tuning."""

    # keyframes
    keyframe_distance_m: float = Field(0.20, gt=0, description="New keyframe after this much travel")
    keyframe_angle_rad: float = Field(math.radians(10), gt=0, description="... or this much rotation")
    # scans
    scan_max_range_m: float = Field(30.0, gt=0, description="Hits beyond this are not used (matching or mapping)")
    no_return_free_range_m: float = Field(3.5, ge=0, description="A no-return beam clears free space this far")
    min_points: int = Field(20, ge=3, description="Fewer valid hits: the scan is not matched (odometry only)")
    # likelihood field / scan-to-local-map tracking
    match_resolution_m: float = Field(0.05, gt=0, description="Cell size of the likelihood fields")
    match_sigma_m: float = Field(0.05, gt=0, description="Gaussian width of the likelihood field")
    local_map_keyframes: int = Field(40, ge=1, description="Scans match a submap of the last 1/2 to 1 times this many keyframes")
    local_map_radius_m: float = Field(22.0, gt=0, description="Half size of the local map's field")
    match_window_xy_m: float = Field(0.15, ge=0, description="Correlative search half window around odometry")
    match_window_theta_rad: float = Field(math.radians(6), ge=0)
    match_step_theta_rad: float = Field(math.radians(0.5), gt=0)
    match_min_score: float = Field(0.35, ge=0, le=1, description="Mean field value for a match to be used")
    match_cov_scale: float = Field(10.0, gt=0, description="Multiplier of the Hessian covariance (correlated beams)")
    match_sd_floor_xy_m: float = Field(0.01, gt=0)
    match_sd_floor_theta_rad: float = Field(math.radians(0.3), gt=0)
    match_sd_max_xy_m: float = Field(1.0, gt=0)
    match_sd_max_theta_rad: float = Field(0.5, gt=0)
    submap_refresh_xy_m: float = Field(0.01, gt=0, description="A submap field is rebuilt when a member moved this "
                                       "much relative to its anchor keyframe")
    submap_refresh_theta_rad: float = Field(math.radians(0.25), gt=0, description="... or turned this much")
    submap_grow_margin_m: float = Field(5.0, ge=0, description="A local submap's field grows with this much to spare")
    # odometry factor noise: sd = floor + per_m * distance + per_rad * |rotation|
    odom_sd_floor_xy_m: float = Field(0.01, gt=0)
    odom_sd_xy_per_m: float = Field(0.05, ge=0)
    odom_sd_floor_theta_rad: float = Field(math.radians(1.0), gt=0)
    odom_sd_theta_per_rad: float = Field(0.15, ge=0)
    odom_sd_theta_per_m: float = Field(0.10, ge=0)
    odom_jump_m: float = Field(1.0, gt=0, description="Odometry step beyond this + max speed * dt: a glitch, re-anchored")
    odom_jump_rad: float = Field(1.2, gt=0, description="... or beyond this + max turn rate * dt")
    odom_max_speed_mps: float = Field(2.0, gt=0)
    odom_max_turn_radps: float = Field(4.0, gt=0)
    match_recovery_window_xy_m: float = Field(0.6, ge=0, description="A weak match is retried over this window")
    match_recovery_window_theta_rad: float = Field(math.radians(30), ge=0)
    # loop closure
    loop_min_keyframe_gap: int = Field(40, ge=2, description="Candidates are at least this many keyframes older")
    loop_search_radius_m: float = Field(4.0, gt=0, description="Candidates' keyframes lie this near the estimate")
    loop_max_candidates: int = Field(2, ge=0, description="Candidates tried per keyframe (bounded work)")
    loop_every_keyframes: int = Field(1, ge=1, description="Search on every Nth keyframe")
    loop_cooldown_keyframes: int = Field(2, ge=0, description="No normal loop search for this many keyframes after a "
                                         "loop closed (wide searches only start later anyway)")
    loop_submap_stride: int = Field(10, ge=1, description="Candidate submaps are centred on multiples of this (shared)")
    loop_submap_cache: int = Field(24, ge=1, description="Candidate submap fields kept (least recently used dropped)")
    loop_submap_keyframes: int = Field(25, ge=0, description="Neighbours on each side in a candidate's submap")
    loop_window_xy_m: float = Field(1.5, gt=0)
    loop_window_theta_rad: float = Field(math.radians(20), gt=0)
    loop_step_theta_rad: float = Field(math.radians(0.5), gt=0)
    loop_max_levels: int = Field(5, ge=0, description="Branch-and-bound pyramid depth (blocks of 2^l cells)")
    loop_min_score: float = Field(0.55, ge=0, le=1, description="Mean field value to accept a loop closure")
    loop_wide_after_keyframes: int = Field(20, ge=1, description="No loop closed for this many keyframes: ...")
    loop_wide_every_keyframes: int = Field(5, ge=1, description="... search wide on every Nth keyframe")
    loop_wide_radius_m: float = Field(10.0, gt=0)
    loop_wide_window_xy_m: float = Field(5.0, gt=0)
    loop_wide_window_theta_rad: float = Field(math.radians(30), gt=0)
    loop_wide_min_score: float = Field(0.7, ge=0, le=1)
    loop_wide_max_candidates: int = Field(3, ge=0)
    loop_min_points: int = Field(60, ge=3)
    loop_sd_floor_xy_m: float = Field(0.02, gt=0)
    loop_sd_floor_theta_rad: float = Field(math.radians(0.5), gt=0)
    loop_cauchy_k: float = Field(1.0, gt=0, description="Cauchy kernel width (whitened) on loop closures")
    loop_extra_updates: int = Field(2, ge=0, description="Extra iSAM2 iterations after a loop closure")
    # graph
    prior_sd_xy_m: float = Field(1e-3, gt=0)
    prior_sd_theta_rad: float = Field(1e-3, gt=0)
    isam_relinearize_threshold: float = Field(0.01, gt=0)
    isam_relinearize_skip: int = Field(1, ge=1)
    # occupancy grid
    grid_resolution_m: float = Field(0.05, gt=0, description="Occupancy grid cell size (when no grid is given)")
    grid_initial_half_size_m: float = Field(10.0, gt=0)
    grid_margin_m: float = Field(10.0, gt=0, description="A growing grid re-allocates with this much to spare")
    grid_logodds_hit: float = Field(0.85, gt=0)
    grid_logodds_miss: float = Field(-0.4, lt=0)
    grid_logodds_min: float = Field(-2.0, lt=0)
    grid_logodds_max: float = Field(3.5, gt=0)
    grid_rerender_delay_scans: int = Field(5, ge=0, description="Re-render this many scans after a loop closure")
    grid_rerender_min_interval_scans: int = Field(50, ge=1, description="... and at most once per this many scans")
    grid_rerender_shift_m: float = Field(0.02, gt=0, description="Re-render only when a keyframe moved this much "
                                         "from where the grid drew it")
    grid_rerender_shift_rad: float = Field(math.radians(0.5), gt=0, description="... or turned this much")
    grid_rerender_chunk_keyframes: int = Field(5, ge=1, description="A re-render integrates this many keyframes per scan")
    grid_publish_every_frames: int = Field(10, ge=1, description="Publish the grid every N frames")


class AgentConfig(Section):
    reward: Literal["mc", "ub"] = "mc"
    eta: float = Field(1.0, gt=0, description="UB reward 1 + tanh(eta / f(Sigma))")
    collision_reward: float = -100.0
    max_episode_steps: int = Field(1000, ge=1, description="Training truncation (paper: 1000)")
    step_timeout_s: float = Field(10.0, gt=0, description="Deadline for a frame/state after a command")
    entropy_scale_nats: float = Field(20.0, gt=0, description="UB observation: pose entropy / this, clipped to [-1, 1]")
    start: Literal["map", "random"] = Field(
        "map", description="Where reset starts an episode: one of the map's start poses (the paper), or a random "
        "reachable free pose with random_start_clearance_m of clearance and a uniform yaw (drawn by the sim)")
    random_start_clearance_m: float = Field(
        0.4, gt=0, description="Clearance of random starts (agent.start=random): a quarter turn at the turn "
        "actions' 0.167 m radius, plus the 0.12 m collision distance, fits; the map's listed starts have 0.43-0.53 m")


class TrainConfig(Section):
    """``daslam train`` (services/agent/train.py): SB3 PPO with its default hyper-parameters, as the paper."""

    reward: Literal["mc", "ub"] = "mc"
    map: str = Field("env1", description="Training map (paper: Env-1)")
    total_timesteps: int = Field(6_000_000, ge=1, description="Total env steps, across all worlds (paper: 6e6)")
    worlds: int = Field(1, ge=1, le=64, description="Worlds stepped concurrently (one sub-env each)")
    seed: int = 0
    checkpoint_every_steps: int = Field(100_000, ge=1, description="Checkpoint period in env steps (all worlds)")
    ppo: dict[str, Any] = Field(default_factory=dict, description="Overrides of SB3 PPO defaults (empty = paper)")
    torch_threads: int = Field(1, ge=1, description="torch.set_num_threads (2 threads on 2 cores: 15x slower)")
    progress_bar: bool = True
    reset_policy_head: bool = Field(False, description="On --resume, re-initialise the policy's last layer (nearly "
                                    "uniform) and keep the features and critic: escapes a saturated policy")
    policy_head_scale: float = Field(
        1.0, gt=0, le=1, description="On --resume, multiply the policy's last layer by this: below 1 it softens a "
        "saturated policy (its logit gaps shrink by this factor) and keeps its deterministic choices")


class EvalConfig(Section):
    """``daslam eval`` (services/agent/evaluate.py)."""

    runs: int = Field(10, ge=1, description="Runs per map (paper: 10)")
    seed: int = 0
    budget_s: float = Field(1500.0, gt=0, description="Simulated-time budget of one run")
    full_coverage: float = Field(0.99, gt=0, le=1, description="A run ends when this share of observable cells is known")
    deterministic: bool = True


class SupervisorConfig(Section):
    """``daslam up`` (services/supervisor.py): supervisord settings per program."""

    worlds: int = Field(1, ge=1, le=64)
    startretries: int = Field(5, ge=0)
    startsecs: int = Field(1, ge=0, description="A program must stay up this long to count as started")
    stopwaitsecs: int = Field(10, ge=1, description="SIGINT, then SIGKILL after this long")
    ready_timeout_s: float = Field(60.0, gt=0, description="Deadline for every liveliness token after start")


class RecordConfig(Section):
    """Recording with Rerun (shared/recording.py, docs/recording.md). Off by default: costs nothing when off."""

    enabled: bool = Field(False, description="Record this run's services to Rerun")
    run_dir: str | None = Field(None, description="Folder of the <service>-<world>.rrd files (the run folder)")
    recording_id: str | None = Field(None, description="One id per run, shared by every process (default: "
                                        "derived from run_dir)")
    connect_viewer: str | None = Field(None, description="Stream to a running viewer at this gRPC URL "
                                          "instead of writing files, e.g. rerun+http://127.0.0.1:9876/proxy")
    grid_every_frames: int = Field(10, ge=1, description="Log the occupancy grid every N frames")
    trajectory_every_frames: int = Field(5, ge=1, description="Log the trajectories every N frames")
    graph_every_frames: int = Field(10, ge=1, description="Log the pose graph at most every N frames")
    scan_every_frames: int = Field(1, ge=1, description="Log the LiDAR scan every N frames")
    batch_frames: int = Field(20, ge=1, description="Per-frame data (poses, scans, time series) is sent as "
                              "columns every N frames (5-10x cheaper than one log call each)")
    flush_timeout_s: float = Field(10.0, gt=0, description="Deadline of the flush at exit")


class DaslamConfig(BaseSettings):
    """Root configuration; sections per service."""

    model_config = SettingsConfigDict(env_prefix="DASLAM_", env_nested_delimiter="__", extra="forbid")

    world: str = "w0"
    zenoh: ZenohConfig = ZenohConfig()
    sim: SimConfig = SimConfig()
    slam: SlamConfig = SlamConfig()
    agent: AgentConfig = AgentConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    record: RecordConfig = RecordConfig()

    @model_validator(mode="after")
    def _check(self) -> "DaslamConfig":
        if self.sim.substep_s > self.sim.control_period_s:
            raise ValueError("sim.substep_s must not exceed sim.control_period_s")
        if self.sim.lidar.range_min_m >= self.sim.lidar.range_max_m:
            raise ValueError("sim.lidar.range_min_m must be below sim.lidar.range_max_m")
        return self

    @classmethod
    def settings_customise_sources(
        cls, settings_cls, init_settings, env_settings, dotenv_settings, file_secret_settings
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # init (YAML file merged with CLI flags by load()) would otherwise beat the environment; we want
        # defaults < YAML < env < CLI, so load() applies the env layer itself.
        return (init_settings,)


class ConfigError(ValueError):
    """A config file, variable or flag that does not fit the model; the text names it."""


def _deep_merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


RESERVED_ENV = frozenset({"DASLAM_CONFIG", "DASLAM_LOG", "DASLAM_STATE_DIR"})
"""Environment variables of daslam that are not config fields: the config file, the log level and the folder where
``daslam up`` records itself (services/supervisor.py)."""


def _env_layer(environ: dict[str, str]) -> dict:
    layer: dict = {}
    for name, value in environ.items():
        if not name.startswith("DASLAM_") or name in RESERVED_ENV:
            continue
        path = name[len("DASLAM_") :].lower().split("__")
        node = layer
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = yaml.safe_load(value) if value else value
    return layer


def set_path(tree: dict, dotted: str, value: Any) -> dict:
    """Set ``a.b.c`` in a nested dict (for CLI flags)."""
    node = tree
    *parents, leaf = dotted.split(".")
    for part in parents:
        node = node.setdefault(part, {})
    node[leaf] = value
    return tree


def load(path: str | Path | None = None, overrides: dict | None = None, environ: dict | None = None) -> DaslamConfig:
    """Resolve the config: defaults < YAML ``path`` (or ``$DASLAM_CONFIG``) < environment < ``overrides``."""
    environ = dict(os.environ if environ is None else environ)
    path = path or environ.get("DASLAM_CONFIG")
    tree: dict = {}
    source = "defaults"
    if path:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            tree = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {p} is not valid YAML: {exc}") from None
        if not isinstance(tree, dict):
            raise ConfigError(f"config file {p} must hold a mapping at the top level")
        source = str(p)
    tree = _deep_merge(tree, _env_layer(environ))
    tree = _deep_merge(tree, overrides or {})
    try:
        return DaslamConfig(**tree)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"invalid configuration ({source} + environment + flags): {problems}") from None


def write_resolved(cfg: DaslamConfig, run_dir: str | Path) -> Path:
    """Write the resolved config as ``config.yaml`` into ``run_dir`` (atomically)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    out = run_dir / "config.yaml"
    tmp = out.with_suffix(".yaml.tmp")
    tmp.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    tmp.replace(out)
    return out
