"""``daslam bench``: measurements of the pipeline's parts (a benchmark, not a test).

Each measurement is a function returning a dict of figures; the CLI runs them and prints one table (and JSON).
"""

from __future__ import annotations

import statistics
import time
import timeit

import numpy as np

from daslam.agent.env import ACTIONS
from daslam.shared import messages as msg
from daslam.shared.config import DaslamConfig


def codec() -> dict:
    """Encode/decode cost of a 360-beam frame and a 200x200 grid (microseconds, best of 5 x 20k)."""
    geo = msg.ScanGeometry(0.0, np.pi / 180, 0.12, 3.5, 360)
    frame = msg.Frame(episode=1, seq=1, sim_time_s=0.1, odom_x_m=0.0, odom_y_m=0.0, odom_theta_rad=0.0, v_mps=0.5,
                      w_radps=0.0, collided=False, geometry=geo, ranges=msg.f32_bytes(np.ones(360)))
    grid = msg.Grid(episode=1, seq=1, info=msg.GridInfo(200, 200, 0.05, 0.0, 0.0), cells=bytes(40000))
    fb, gb = msg.encode(frame), msg.encode(grid)

    def us(fn) -> float:
        return min(timeit.repeat(fn, number=20000, repeat=5)) / 20000 * 1e6

    return {"codec_frame_encode_us": us(lambda: msg.encode(frame)), "codec_frame_decode_us": us(lambda: msg.decode(fb, msg.Frame)),
            "codec_grid_encode_us": us(lambda: msg.encode(grid)), "codec_grid_decode_us": us(lambda: msg.decode(gb, msg.Grid)),
            "codec_frame_bytes": len(fb), "codec_grid_bytes": len(gb)}


def sim_step(cfg: DaslamConfig, steps: int = 5000, map_name: str = "env1") -> dict:
    """Per-step cost of the simulator service logic (motion, collision queries, 360-beam scan, frame encoding),
    random paper actions on ``map_name``, resets included (not timed)."""
    from daslam.sim.main import Simulator

    sim = Simulator(cfg)
    rng = np.random.default_rng(0)
    costs: list[float] = []
    episode = 0
    while len(costs) < steps:
        episode += 1
        sim.handle_reset(msg.SimReset(episode=episode, map=map_name, seed=episode, start_index=episode))
        for seq in range(1, 1001):
            v, w = ACTIONS[rng.integers(3)]
            t0 = time.perf_counter()
            frame, truth = sim.step(v, w, seq)
            msg.encode(frame)
            msg.encode(truth)
            costs.append(time.perf_counter() - t0)
            if frame.collided or len(costs) >= steps:
                break
    sim.close()
    return {"sim_step_ms_p50": 1e3 * statistics.median(costs), "sim_step_ms_p99": 1e3 * float(np.percentile(costs, 99)),
            "sim_beams": cfg.sim.lidar.beams}


# --- transport -----------------------------------------------------------------------------------------------
def pong_main(endpoint: str) -> None:
    """The far end of the ping-pong: echo every ping as a pong (run in its own process)."""
    import queue

    from daslam.shared import keys
    from daslam.shared.transport import open_session

    q: queue.SimpleQueue = queue.SimpleQueue()
    with open_session(endpoint) as session:
        pub = session.declare_publisher(keys.bench_ping("pong"), express=True)
        sub = session.declare_subscriber(keys.bench_ping("ping"), lambda s: q.put(s.payload.to_bytes()))
        token = session.liveliness().declare_token(keys.alive("_bench", "pong"))
        while (data := q.get()) != b"stop":
            pub.put(data)  # from the main thread, as every service does
        token.undeclare()
        sub.undeclare()
        pub.undeclare()


def _median_round_trip_us(send, receive, rounds: int, warmup: int = 100) -> float:
    """Median of ``rounds`` timed ``send(); receive()`` round trips after ``warmup`` untimed ones (microseconds)."""
    for _ in range(warmup):
        send()
        receive()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        send()
        receive()
        times.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(times)


def os_wakeup_rtt(rounds: int = 3000) -> dict:
    """Median round trip of one byte between two processes over pipes (microseconds): two wake-ups of a blocked
    process and nothing else, the floor under every hop of the pipeline. On a VM whose idle vCPUs halt at once,
    this is where the wake-up cost shows."""
    import os
    import subprocess
    import sys

    echo = "import os\nwhile (b := os.read(0, 1)) != b'q':\n    os.write(1, b)"
    proc = subprocess.Popen([sys.executable, "-c", echo], stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)
    w, r = proc.stdin.fileno(), proc.stdout.fileno()
    try:
        rtt = _median_round_trip_us(lambda: os.write(w, b"x"), lambda: os.read(r, 1), rounds)
        os.write(w, b"q")
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    return {"os_wakeup_rtt_us": rtt}


def cpu_idle_poll_ns() -> dict:
    """The guest's halt-poll time (``/sys/module/haltpoll/parameters/guest_halt_poll_ns``; None without the
    cpuidle-haltpoll driver): how long an idle vCPU spins before it halts, which sets what a wake-up costs."""
    from pathlib import Path

    path = Path("/sys/module/haltpoll/parameters/guest_halt_poll_ns")
    try:
        return {"cpu_idle_poll_ns": int(path.read_text())}
    except (OSError, ValueError):
        return {"cpu_idle_poll_ns": None}


def zenoh_rtt(endpoint: str, rounds: int = 2000) -> dict:
    """Median round trip of a small message between two processes through the router (microseconds)."""
    import queue
    import subprocess
    import sys

    import zenoh

    from daslam.shared import keys
    from daslam.shared.transport import open_session, wait_alive

    proc = subprocess.Popen([sys.executable, "-c", f"from daslam.bench import pong_main; pong_main({endpoint!r})"])
    q: queue.SimpleQueue = queue.SimpleQueue()
    try:
        with open_session(endpoint) as session:
            wait_alive(session, [keys.alive("_bench", "pong")], 20.0)
            pub = session.declare_publisher(keys.bench_ping("ping"), express=True,
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            sub = session.declare_subscriber(keys.bench_ping("pong"), lambda s: q.put(s.payload.to_bytes()))
            payload = bytes(64)
            rtt = _median_round_trip_us(lambda: pub.put(payload), lambda: q.get(timeout=5.0), rounds)
            pub.put(b"stop")
            sub.undeclare()
            pub.undeclare()
    finally:
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
    return {"zenoh_rtt_us": rtt}


# --- compute limits ------------------------------------------------------------------------------------------
def vec_steps_per_s(venv, steps: int, warmup_steps: int = 200, on_step=None, on_start=None) -> float:
    """Aggregate steps/s of random paper actions through ``venv`` (resets included, after a warm-up that fills the
    JIT and map caches and Zenoh's routes); ``on_start()`` runs when the timed part starts, ``on_step(done)`` after
    each vector step."""
    worlds = venv.num_envs
    rng = np.random.default_rng(0)
    venv.reset()
    for _ in range(max(1, warmup_steps // worlds)):
        venv.step(rng.integers(0, 3, worlds))
    if on_start is not None:
        on_start()
    done, t0 = 0, time.perf_counter()
    while done < steps:
        venv.step(rng.integers(0, 3, worlds))
        done += worlds
        if on_step is not None:
            on_step(done)
    return done / (time.perf_counter() - t0)


def inprocess(cfg: DaslamConfig, steps: int) -> dict:
    """The zero-transport limit: the same sim and SLAM logic in this process, behind the same adapter
    (:class:`ActiveSlamEnv` in a :class:`LockstepVecEnv`) as the lock-step figures, so the difference is transport."""
    from daslam.agent.env import ActiveSlamEnv
    from daslam.agent.vec_env import LockstepVecEnv
    from daslam.inprocess import InProcessWorld

    venv = LockstepVecEnv([lambda: ActiveSlamEnv(world="w0", reward="mc", map="env1", config=cfg,
                                                 client=InProcessWorld(cfg))])
    venv.seed(0)
    try:
        return {"inprocess_steps_per_s": vec_steps_per_s(venv, steps)}
    finally:
        venv.close()


def learner_ceiling(steps: int) -> dict:
    """PPO (SB3 defaults) on a zero-cost env with the ActiveSlam spaces, 2 in-process envs, one torch thread."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from daslam.agent.env import OBS_SIZE

    torch.set_num_threads(1)

    class ZeroCost(gym.Env):
        observation_space = gym.spaces.Box(0.0, 1.0, (OBS_SIZE,), np.float32)
        action_space = gym.spaces.Discrete(3)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(OBS_SIZE, np.float32), {}

        def step(self, action):
            self.t += 1
            return np.zeros(OBS_SIZE, np.float32), 0.0, False, self.t >= 1000, {}

    env = DummyVecEnv([ZeroCost, ZeroCost])
    model = PPO("MlpPolicy", env, seed=0, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    rate = model.num_timesteps / (time.perf_counter() - t0)
    env.close()
    return {"learner_ceiling_steps_per_s": rate}


# --- the lock-step pipeline ----------------------------------------------------------------------------------
def _service_pids(launch) -> dict[str, int]:
    return {p.name: p.popen.pid for p in launch.procs}


def _cpu_s(pids: dict[str, int]) -> dict[str, float]:
    """CPU seconds (user + system) used so far by each process, and by this one as ``agent``."""
    import os

    import psutil

    out = {}
    for name, pid in {**pids, "agent": os.getpid()}.items():
        t = psutil.Process(pid).cpu_times()
        out[name] = t.user + t.system
    return out


def _rss_mb(pids: dict[str, int]) -> dict[str, float]:
    import os

    import psutil

    out = {name: psutil.Process(pid).memory_info().rss / 2**20 for name, pid in pids.items()}
    out["agent"] = psutil.Process(os.getpid()).memory_info().rss / 2**20
    return out


def lockstep(cfg: DaslamConfig, worlds: int, steps: int, run_dir, rss_every: int = 0) -> dict:
    """Aggregate lock-step steps/s through the VecEnv over ``worlds`` worlds (router, sim and SLAM processes),
    random paper actions on env1, resets included. With ``rss_every``, also the services' memory over time.
    ``cpu_us_per_step``: CPU time per aggregate step of each process over the timed part (the agent is this
    process: the env adapter and the random policy); their sum against the wall time per step tells a pipeline
    that waits from one that computes."""
    from daslam.agent.vec_env import ZenohVecEnv, world_ids
    from daslam.launch import Launch, free_endpoint

    cfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"router_endpoint": free_endpoint()})})
    ids = world_ids(worlds)
    rss: list[tuple[int, dict[str, float]]] = []
    with Launch(cfg, run_dir) as launch:
        launch.router()
        for w in ids:
            launch.service("sim", w)
            launch.service("slam", w)
        launch.wait_ready()
        venv = ZenohVecEnv(cfg, ids, reward="mc", map="env1", seed=0)

        last_done = [0]

        def on_step(done: int) -> None:
            last_done[0] = done
            if rss_every and done % rss_every < worlds:
                rss.append((done, _rss_mb(_service_pids(launch))))

        cpu0: dict[str, float] = {}
        try:
            rate = vec_steps_per_s(venv, steps, on_step=on_step,
                                   on_start=lambda: cpu0.update(_cpu_s(_service_pids(launch))))
            cpu1 = _cpu_s(_service_pids(launch))
            cpu = {name: 1e6 * (cpu1[name] - cpu0[name]) / last_done[0] for name in cpu1}
        finally:
            venv.close()
    return {"steps_per_s": rate, "rss": rss, "cpu_us_per_step": cpu}


def rss_summary(samples: list[tuple[int, dict[str, float]]]) -> dict:
    """Memory after the last sample, and whether any process kept growing (more than 10 MB and 10% over the
    second half of the run)."""
    if not samples:
        return {"rss_mb": None, "rss_growing": None}
    last = samples[-1][1]
    mid = samples[len(samples) // 2][1]
    growing = {name: last[name] - mid[name] > max(10.0, 0.1 * mid[name]) for name in last}
    return {"rss_mb": {k.split("-")[0]: round(v, 1) for k, v in last.items()}, "rss_growing": any(growing.values()),
            "rss_growing_by_process": growing}


# --- training ------------------------------------------------------------------------------------------------
def train_throughput(cfg: DaslamConfig, steps: int, run_dir) -> dict:
    """End-to-end PPO training steps/s over 2 worlds (SB3 defaults, one torch thread)."""
    from daslam.agent.train import train

    tc = cfg.train.model_copy(update={"total_timesteps": steps, "worlds": 2, "progress_bar": False,
                                      "checkpoint_every_steps": 10 * steps})
    summary = train(cfg.model_copy(update={"train": tc}), out=run_dir, echo=lambda *_: None)
    return {"train_steps_per_s": summary["steps_per_s"]}


# --- SLAM ----------------------------------------------------------------------------------------------------
def slam_latency(cfg: DaslamConfig, targets=(1000, 5000), window: int = 100, map_name: str = "env3",
                 max_steps: int = 400_000, budget_s: float | None = None) -> dict:
    """Per-frame SLAM update time (``Slam.process`` including keyframe, loop-closure and re-render work) around
    ``targets`` keyframes, on a long drive of the wall-avoiding reflex in the sim (same episode throughout).
    A target not reached within ``budget_s`` of wall time gives None."""
    from daslam.agent.demo import reflex
    from daslam.sim.main import Simulator
    from daslam.slam.core import Slam

    sim = Simulator(cfg)
    reply = sim.handle_reset(msg.SimReset(episode=1, map=map_name, seed=0))
    slam = Slam(cfg.slam)
    slam.reset(reply.start_pose, reply.grid, msg.unpack_mask(reply.observable, reply.grid))
    frame = msg.decode(reply.frame, msg.Frame)
    times: dict[int, list[float]] = {t: [] for t in targets}
    curve: list[tuple[int, float]] = []  # (keyframes, ms) of every frame, thinned for the plot
    keyframes, seq, stuck = 1, 0, 0
    goal = max(targets) + window
    t_start = time.perf_counter()
    while keyframes < goal and seq < max_steps:
        if budget_s is not None and time.perf_counter() - t_start > budget_s:
            break
        ranges = frame.ranges_array()
        v, w = (0.0, 0.6) if stuck > 0 else reflex(ranges, frame.geometry.range_max_m)
        stuck = max(0, stuck - 1)
        seq += 1
        frame, _ = sim.step(v, w, seq)
        if frame.collided:
            stuck = 10  # turn in place away from the wall, then drive on
        t0 = time.perf_counter()
        est = slam.process(frame.ranges_array(), frame.geometry, frame.odom, frame.sim_time_s)
        dt_ms = 1e3 * (time.perf_counter() - t0)
        keyframes = est.keyframes
        for t in targets:
            if abs(keyframes - t) <= window:
                times[t].append(dt_ms)
        if seq % 10 == 0 or est.loop_closed:
            curve.append((keyframes, dt_ms))
    sim.close()
    out: dict = {"slam_frames": seq, "slam_keyframes_reached": keyframes, "slam_curve": curve}
    for t in targets:
        label = f"{t / 1000:g}k"
        vals = times[t]
        out[f"slam_update_ms_p50_{label}"] = float(np.percentile(vals, 50)) if vals else None
        out[f"slam_update_ms_p99_{label}"] = float(np.percentile(vals, 99)) if vals else None
    return out


def slam_offline(cfg: DaslamConfig, bag, relations, t_max_s: float | None = None) -> dict:
    """Offline speed on a real log: log duration / runtime (``slam_offline_realtime_factor``)."""
    from daslam.slam.offline import run_slam_eval

    res = run_slam_eval(bag, relations, cfg.slam, progress=False, t_max_s=t_max_s)
    return {"slam_offline_realtime_factor": res["realtime_factor"], "slam_offline_trans_err_m": res["trans_err_mean_m"],
            "slam_offline_log_s": res["data_duration_s"]}


# --- the whole benchmark -------------------------------------------------------------------------------------
def shared_data() -> "Path":
    """../shared/data beside the checkout (absent for a user who cloned only the project)."""
    from pathlib import Path

    return Path(__file__).resolve().parents[1].parent / "shared" / "data"


def run_all(cfg: DaslamConfig, quick: bool, work_dir, plots_dir=None, echo=print) -> dict:
    """Every figure of docs/performance.md in one run on this machine; ``quick`` shortens every run."""
    import platform
    from pathlib import Path

    import psutil

    work_dir = Path(work_dir)
    n = 2000 if quick else 10000
    fig: dict = {"quick": quick, "machine": f"{platform.machine()}, {psutil.cpu_count()} cores, "
                                           f"{psutil.virtual_memory().total / 2**30:.0f} GiB, Python {platform.python_version()}"}
    notes: list[str] = []

    def stage(name, fn, *args, **kwargs):
        echo(f"bench: {name} ...")
        t0 = time.perf_counter()
        result = fn(*args, **kwargs)
        echo(f"bench: {name} done in {time.perf_counter() - t0:.0f} s")
        return result

    fig.update(stage("codec", codec))
    fig.update(stage("sim step", sim_step, cfg, steps=n))
    fig.update(stage("in-process sim + SLAM", inprocess, cfg, n))
    per_world = {}
    for k in (1, 2, 4):
        res = stage(f"lock-step, {k} world(s)", lockstep, cfg, k, n, work_dir / f"lockstep-{k}",
                    rss_every=(n // 10 if k == 1 else 0))
        per_world[k] = res["steps_per_s"]
        fig[f"lockstep_steps_per_s_{k}world{'s' if k > 1 else ''}"] = res["steps_per_s"]
        if k == 1:
            fig.update(rss_summary(res["rss"]))
            fig["rss_after_steps"] = n
            fig["cpu_us_per_step_1world"] = res["cpu_us_per_step"]
    fig["transport_efficiency"] = fig["lockstep_steps_per_s_1world"] / fig["inprocess_steps_per_s"]
    fig["transport_overhead_us"] = 1e6 * (1 / fig["lockstep_steps_per_s_1world"] - 1 / fig["inprocess_steps_per_s"])
    from daslam.launch import Launch, free_endpoint

    rcfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"router_endpoint": free_endpoint()})})
    with Launch(rcfg, work_dir / "rtt") as launch:
        launch.router()
        launch.wait_ready()
        fig.update(stage("Zenoh round trip", zenoh_rtt, rcfg.zenoh.router_endpoint))
    fig["transport_overhead_over_rtt"] = fig["transport_overhead_us"] / fig["zenoh_rtt_us"]
    fig.update(stage("OS wake-up round trip", os_wakeup_rtt))
    fig.update(cpu_idle_poll_ns())
    train_steps = 4096 if quick else 16384
    fig.update(stage("PPO learner ceiling", learner_ceiling, train_steps))
    fig.update(stage("PPO training, 2 worlds", train_throughput, cfg, train_steps, work_dir / "train"))
    fig["train_efficiency"] = fig["train_steps_per_s"] / fig["learner_ceiling_steps_per_s"]
    fig["hours_for_6e6_steps"] = 6e6 / fig["train_steps_per_s"] / 3600
    lat = stage("SLAM update vs keyframes", slam_latency, cfg, window=50 if quick else 100,
                budget_s=90.0 if quick else None)
    curve = lat.pop("slam_curve")
    fig.update(lat)
    for key in ("slam_update_ms_p50_5k", "slam_update_ms_p50_1k"):
        if fig[key] is None:
            notes.append(f"{key[:-7]}*_{key[-2:]}: {lat['slam_keyframes_reached']} keyframes reached within the "
                         "--quick budget of 90 s")
    intel = shared_data() / "slam" / "intel.sort.bag"
    if intel.exists():
        fig.update(stage("SLAM offline on Intel", slam_offline, cfg, intel, intel.with_suffix("").with_suffix(".relations"),
                         t_max_s=300.0 if quick else None))
        if quick:
            notes.append("slam_offline_realtime_factor: first 300 s of the Intel log (--quick)")
    else:
        fig["slam_offline_realtime_factor"] = None
        notes.append(f"slam_offline_realtime_factor: {intel} is absent")
    fig["notes"] = notes
    if plots_dir is not None:
        plot(per_world, curve, Path(plots_dir))
    return fig


def plot(per_world: dict[int, float], curve: list[tuple[int, float]], plots_dir) -> None:
    """The growth curves: steps/s against worlds, SLAM update time against keyframes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plots_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
    ks = sorted(per_world)
    ax.plot(ks, [per_world[k] for k in ks], "o-", label="lock-step, random policy")
    ax.axhline(5, color="grey", ls="--", label="original ROS + Gazebo ceiling (5/s)")
    ax.set_xlabel("worlds")
    ax.set_ylabel("aggregate steps/s")
    ax.set_xticks(ks)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(plots_dir / "perf_worlds.png")
    plt.close(fig)
    if curve:
        kf, ms = np.array(curve).T
        fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
        ax.scatter(kf, ms, s=2, alpha=0.4)
        ax.set_yscale("log")
        ax.set_xlabel("keyframes in the graph")
        ax.set_ylabel("SLAM update per frame (ms)")
        fig.tight_layout()
        fig.savefig(plots_dir / "perf_slam.png")
        plt.close(fig)
