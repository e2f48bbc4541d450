"""The ``daslam`` command line."""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

from daslam.shared import config as config_mod
from daslam.shared.config import ConfigError, DaslamConfig

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Deep Active SLAM: simulator, SLAM and PPO agents as processes over Zenoh.")
console = Console(stderr=True)

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="YAML config file (see docs/config.md)")]
RouterOpt = Annotated[Optional[str], typer.Option("--router", help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447")]
WorldOpt = Annotated[Optional[str], typer.Option("--world", help="World id (a key-expression chunk)")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="Override a config value: section.field=value")]


def _logging(level: str = "INFO") -> None:
    logging.basicConfig(level=os.environ.get("DASLAM_LOG", level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def resolve(config: Path | None, router: str | None = None, world: str | None = None,
            sets: list[str] | None = None) -> DaslamConfig:
    """Defaults < YAML < environment < flags; a bad value exits with a message naming it."""
    import yaml

    overrides: dict = {}
    for item in sets or []:
        if "=" not in item:
            _fail(f"--set {item!r}: expected section.field=value")
        path, value = item.split("=", 1)
        config_mod.set_path(overrides, path, yaml.safe_load(value))
    if router:
        config_mod.set_path(overrides, "zenoh.router_endpoint", router)
    if world:
        config_mod.set_path(overrides, "world", world)
    try:
        return config_mod.load(config, overrides)
    except ConfigError as exc:
        _fail(str(exc))


def _interruptible() -> None:
    """SIGINT and SIGTERM both raise KeyboardInterrupt, so a command that started services stops them on either
    (also when it was started in the background of a shell, which leaves SIGINT ignored)."""
    def interrupt(signum, _frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)


def _recording(cfg: DaslamConfig, record: bool, connect_viewer: str | None, out: Path | None,
               prefix: str) -> tuple[DaslamConfig, Path | None]:
    """Apply ``--record`` / ``--connect-viewer`` (before the run writes its config): a run folder is then needed."""
    from daslam.shared import recording

    if not (record or connect_viewer):
        return cfg, out
    out = out or recording.default_run_dir(prefix)
    return recording.from_flags(cfg, record, connect_viewer, out), out


def _fail(message: str, code: int = 2) -> None:
    console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


# --- services ------------------------------------------------------------------------------------------------
@app.command()
def router(endpoint: Annotated[str, typer.Option(help="Endpoint to listen on")] = config_mod.DEFAULT_ROUTER,
           config: ConfigOpt = None) -> None:
    """Run the Zenoh router (router mode, explicit endpoint, no multicast scouting)."""
    from daslam.shared import router as router_mod
    from daslam.shared.transport import ServiceUnavailable

    _logging()
    cfg = resolve(config, router=endpoint)
    try:
        router_mod.main(cfg.zenoh.router_endpoint, cfg.zenoh.lease_ms)
    except ServiceUnavailable as exc:
        _fail(str(exc), 1)


@app.command()
def sim(config: ConfigOpt = None, router: RouterOpt = None, world: WorldOpt = None, set_: SetOpt = None,
        mode: Annotated[Optional[str], typer.Option(help="lockstep | free")] = None) -> None:
    """Run a simulator service for one world."""
    from daslam.shared.transport import ServiceUnavailable
    from daslam.sim.main import main

    _logging()
    cfg = resolve(config, router, world, (set_ or []) + ([f"sim.mode={mode}"] if mode else []))
    try:
        main(cfg)
    except ServiceUnavailable as exc:
        _fail(str(exc), 1)


# --- main job ------------------------------------------------------------------------------------------------
RecordOpt = Annotated[bool, typer.Option("--record", help="Record every service to Rerun: one .rrd per service in "
                                                          "the run folder (daslam replay RUN_DIR)")]
ViewerOpt = Annotated[Optional[str], typer.Option("--connect-viewer", help="Stream the recording to a running Rerun "
                                                  "viewer at this gRPC URL instead (rerun+http://HOST:9876/proxy)")]


@app.command()
def run(config: ConfigOpt = None, set_: SetOpt = None,
        map_name: Annotated[str, typer.Option("--map", help="Built-in map name or map_server YAML")] = "env2",
        agent: Annotated[str, typer.Option(help="mc, ub (shipped in models/) or a PPO model .zip")] = "mc",
        seconds: Annotated[Optional[float], typer.Option(help="Simulated-time budget (default eval.budget_s)")] = None,
        seed: Annotated[int, typer.Option(help="Seed of the episode")] = 0,
        out: Annotated[Optional[Path], typer.Option(help="Run folder (default runs/run-<time>)")] = None,
        json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the summary as JSON")] = None,
        record: RecordOpt = False, connect_viewer: ViewerOpt = None) -> None:
    """The main job: start everything, run the shipped MC agent on Env-2, print the metrics, write a PNG of the map
    with the trajectory, stop everything."""
    from daslam.agent.evaluate import AgentNotFound, main_job

    _logging("WARNING")
    _interruptible()
    cfg = resolve(config, sets=set_)
    cfg, out = _recording(cfg, record, connect_viewer, out, "run")
    try:
        summary = main_job(cfg, map_name, agent=agent, seed=seed, out=out, budget_s=seconds,
                           echo=lambda text: console.print(text))
    except AgentNotFound as exc:
        _fail(str(exc), 1)
    _print_summary(summary)
    if json_out:
        json_out.write_text(json.dumps(summary, indent=2))


@app.command()
def drive(config: ConfigOpt = None, set_: SetOpt = None,
          map_name: Annotated[str, typer.Option("--map", help="Built-in map name or map_server YAML")] = "env2",
          seconds: Annotated[float, typer.Option(help="Simulated seconds to drive")] = 20.0,
          seed: Annotated[int, typer.Option(help="Seed of the episode")] = 0,
          out: Annotated[Optional[Path], typer.Option(help="Run folder (default runs/run-<time>)")] = None,
          json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the summary as JSON")] = None,
          record: RecordOpt = False, connect_viewer: ViewerOpt = None) -> None:
    """Simulator only: start a router and a sim, drive with a wall-avoiding reflex, print what it saw, stop."""
    from daslam.agent.demo import drive_demo

    _logging("WARNING")
    _interruptible()
    cfg = resolve(config, sets=set_)
    cfg, out = _recording(cfg, record, connect_viewer, out, "run")
    summary = drive_demo(cfg, map_name, seconds, seed, out)
    _print_summary(summary)
    if json_out:
        json_out.write_text(json.dumps(summary, indent=2))


def _print_summary(summary: dict) -> None:
    table = Table(title=f"daslam run on {summary.get('map')}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in summary.items():
        table.add_row(k, f"{v:.3f}" if isinstance(v, float) else str(v))
    Console().print(table)


@app.command()
def slam(config: ConfigOpt = None, router: RouterOpt = None, world: WorldOpt = None, set_: SetOpt = None) -> None:
    """Run a SLAM service for one world."""
    from daslam.shared.transport import ServiceUnavailable
    from daslam.slam.main import main

    _logging()
    cfg = resolve(config, router, world, set_)
    try:
        main(cfg)
    except ServiceUnavailable as exc:
        _fail(str(exc), 1)


@app.command("slam-eval")
def slam_eval(bag: Annotated[Path, typer.Argument(help="ROS 1 bag with /scan and /odom", exists=True, dir_okay=False)],
              relations: Annotated[Optional[Path], typer.Option(help="Reference relations (t1 t2 x y z r p yaw)",
                                                                exists=True, dir_okay=False)] = None,
              json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the metrics as JSON")] = None,
              map_png: Annotated[Optional[Path], typer.Option("--map-png", help="Write the map with the trajectory")] = None,
              trajectory: Annotated[Optional[Path], typer.Option(help="Write every scan's pose (TUM format)")] = None,
              config: ConfigOpt = None, set_: SetOpt = None) -> None:
    """Run the SLAM offline on a ROS 1 bag and score it with the Kümmerle et al. 2009 relation metric."""
    from daslam.slam.offline import run_slam_eval

    _logging("WARNING")
    cfg = resolve(config, sets=set_)
    result = run_slam_eval(bag, relations, cfg.slam, json_out=json_out, map_png=map_png, trajectory_tum=trajectory)
    table = Table(title=f"slam-eval {bag.name}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in result.items():
        if not isinstance(v, (dict, list)):  # the resolved config and per-relation detail are in --json
            table.add_row(k, f"{v:.4f}" if isinstance(v, float) else str(v))
    Console().print(table)


@app.command()
def bench(quick: Annotated[bool, typer.Option(help="Shorter runs (same keys, within 5 minutes)")] = False,
          json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the figures as JSON")] = None,
          plots: Annotated[Optional[Path], typer.Option(help="Write the growth curves (PNG) into this folder")] = None,
          config: ConfigOpt = None, set_: SetOpt = None) -> None:
    """Measure the whole pipeline against its limits and print a table (see docs/performance.md)."""
    import tempfile

    from daslam import bench as bench_mod

    _logging("WARNING")
    _interruptible()
    cfg = resolve(config, sets=set_)
    with tempfile.TemporaryDirectory(prefix="daslam-bench-") as work:
        figures = bench_mod.run_all(cfg, quick, work, plots, echo=lambda m: console.print(m))
    table = Table(title=f"daslam bench{' --quick' if quick else ''} ({figures['machine']})")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for k, v in figures.items():
        if k not in ("machine", "notes"):
            if isinstance(v, dict):
                v = {name: round(x, 1) if isinstance(x, float) else x for name, x in v.items()}
            table.add_row(k, f"{v:.3f}" if isinstance(v, float) else str(v))
    Console().print(table)
    for note in figures["notes"]:
        console.print(f"note: {note}")
    if json_out:
        json_out.write_text(json.dumps(figures, indent=2))


@app.command()
def replay(run_dir: Annotated[Path, typer.Argument(help="Run folder with the .rrd recordings of a --record run")],
           summary: Annotated[bool, typer.Option("--summary",
                                                 help="Print what the recordings hold (no viewer)")] = False,
           json_out: Annotated[Optional[Path], typer.Option("--json", help="With --summary: write it as JSON")] = None,
           render: Annotated[Optional[Path], typer.Option("--render", help="Render the run's end to a PNG "
                                                          "(map view + metrics, from the recorded data)")] = None,
           print_command: Annotated[bool, typer.Option("--print-command", help="Print the viewer command only")]
           = False) -> None:
    """Open the Rerun viewer on all of a run's recordings together, or summarise them headless (--summary)."""
    from daslam import replay as replay_mod

    _logging("WARNING")
    try:
        if summary or json_out:
            info = replay_mod.summarize(run_dir)
            replay_mod.print_summary(info)
            if json_out:
                json_out.write_text(json.dumps(info, indent=2))
        if render:
            console.print(f"wrote {replay_mod.render(run_dir, render)}")
        if print_command:
            print(" ".join(replay_mod.viewer_command(run_dir)))
        if not (summary or json_out or render or print_command):
            code = replay_mod.open_viewer(run_dir)
            if code:
                _fail(f"the viewer exited with code {code}", 1)
    except FileNotFoundError as exc:
        _fail(str(exc), 1)


# --- supervisor: up / status / down (services/supervisor.py, docs/agents.md) ---------------------------------
@app.command()
def up(worlds: Annotated[Optional[int], typer.Option("--worlds", min=1, max=64,
                                                     help="Worlds to start (w0..w{K-1}), each a sim + a slam")] = None,
       router: RouterOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
       out: Annotated[Optional[Path], typer.Option(help="Run folder (default runs/up-<time>)")] = None,
       timeout: Annotated[Optional[float], typer.Option(min=1, help="Readiness deadline in s")] = None,
       record: RecordOpt = False, connect_viewer: ViewerOpt = None) -> None:
    """Start the router and K worlds under supervisord (foreground); print "ready"; Ctrl-C stops all."""
    from daslam import supervisor as sup
    from daslam.shared.transport import ServiceUnavailable

    _logging("WARNING")
    cfg = resolve(config, router, sets=set_)
    cfg, out = _recording(cfg, record, connect_viewer, out, "up")
    try:
        code = sup.up(cfg, worlds or cfg.supervisor.worlds, out, timeout, echo=lambda m: print(m, flush=True))
    except (sup.SupervisorError, ServiceUnavailable) as exc:
        _fail(str(exc), 1)
    raise typer.Exit(code)


@app.command()
def status(json_: Annotated[bool, typer.Option("--json", help="Print JSON")] = False) -> None:
    """Name, state and pid of every process of the running `daslam up` (exit 1 if none runs)."""
    from daslam import supervisor as sup

    try:
        st = sup.status()
    except sup.SupervisorError as exc:
        _fail(str(exc), 1)
    if json_:
        print(json.dumps(st, indent=2))
        return
    table = Table(title=f"daslam up at {st['endpoint']} ({st['run_dir']})")
    for col in ("name", "state", "pid", "description"):
        table.add_column(col)
    for p in st["processes"]:
        table.add_row(p["name"], p["state"], str(p["pid"] or "-"), p["description"])
    Console().print(table)


@app.command()
def down(timeout: Annotated[float, typer.Option(min=1, help="Deadline for everything to stop, s")] = 30.0) -> None:
    """Stop the running `daslam up` (every process, then supervisord); exit 1 if none runs."""
    from daslam import supervisor as sup

    try:
        rec = sup.down(timeout)
    except sup.SupervisorError as exc:
        _fail(str(exc), 1)
    print(f"stopped the daslam up of {rec['run_dir']}")


# --- agents: train / eval (services/agent/train.py, evaluate.py) ---------------------------------------------
class Reward(str, Enum):
    mc = "mc"
    ub = "ub"


ConnectOpt = Annotated[Optional[str], typer.Option(
    "--connect", help="Use the worlds w0.. behind this router instead of starting services")]


@app.command()
def train(reward: Annotated[Reward, typer.Option(help="mc (map completeness) or ub (uncertainty)")] = Reward.mc,
          map_name: Annotated[Optional[str], typer.Option("--map", help="Built-in map or map_server YAML")] = None,
          steps: Annotated[Optional[int], typer.Option(min=1, help="Total timesteps (a resumed run continues "
                                                               "toward it)")] = None,
          worlds: Annotated[Optional[int], typer.Option(min=1, max=64, help="Worlds stepped concurrently")] = None,
          out: Annotated[Optional[Path], typer.Option(help="Run folder (default runs/train-<reward>-<time>)")] = None,
          resume: Annotated[Optional[Path], typer.Option(help="Checkpoint .zip to continue", exists=True,
                                                         dir_okay=False)] = None,
          seed: Annotated[Optional[int], typer.Option(help="Seed")] = None,
          connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
          record: RecordOpt = False, connect_viewer: ViewerOpt = None) -> None:
    """Train a PPO agent (SB3 defaults) on N worlds; TensorBoard, Monitor CSV, checkpoints in the run folder."""
    from daslam.shared.transport import ServiceUnavailable

    _logging("WARNING")
    _interruptible()
    sets = list(set_ or []) + [f"train.reward={reward.value}"]
    for name, value in (("map", map_name), ("total_timesteps", steps), ("worlds", worlds), ("seed", seed)):
        if value is not None:
            sets.append(f"train.{name}={value}")
    cfg = resolve(config, sets=sets)
    cfg, out = _recording(cfg, record, connect_viewer, out, f"train-{reward.value}")
    from daslam.agent.train import train as train_fn

    try:
        summary = train_fn(cfg, out, resume, connect, echo=lambda m: console.print(m))
    except (ServiceUnavailable, FileNotFoundError, ValueError) as exc:
        _fail(str(exc), 1)
    _print_table(f"daslam train ({cfg.train.reward} on {cfg.train.map})", summary)


@app.command("eval")
def eval_(agent: Annotated[str, typer.Option(help="mc, ub (the shipped models/) or a PPO model .zip")] = "mc",
          map_name: Annotated[str, typer.Option("--map", help="Built-in map or map_server YAML")] = "env2",
          runs: Annotated[Optional[int], typer.Option(min=1, help="Runs (default eval.runs = 10)")] = None,
          out: Annotated[Optional[Path], typer.Option(help="Folder for each run's map (YAML+PGM, PNG) and "
                                                           "trajectories (TUM)")] = None,
          json_out: Annotated[Optional[Path], typer.Option("--json", help="Write {summary, runs} as JSON")] = None,
          reward: Annotated[Optional[Reward], typer.Option(help="Observation kind of a .zip without a config "
                                                                "beside it")] = None,
          seed: Annotated[Optional[int], typer.Option(help="Seed of run 0 (run i: seed + i)")] = None,
          budget: Annotated[Optional[float], typer.Option(min=0.1, help="Simulated-time budget per run, s")] = None,
          in_process: Annotated[bool, typer.Option("--in-process", help="Run sim and SLAM in this process, no "
                                                   "router or services: the same runs, faster")] = False,
          connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
          record: RecordOpt = False, connect_viewer: ViewerOpt = None) -> None:
    """Evaluate an agent: N runs with the deterministic policy; summary and per-run metrics."""
    from daslam.agent.evaluate import AgentNotFound, evaluate
    from daslam.shared.transport import ServiceUnavailable

    _logging("WARNING")
    _interruptible()
    sets = list(set_ or [])
    if seed is not None:
        sets.append(f"eval.seed={seed}")
    if budget is not None:
        sets.append(f"eval.budget_s={budget}")
    cfg = resolve(config, sets=sets)
    cfg, out = _recording(cfg, record, connect_viewer, out, "eval")
    try:
        report = evaluate(cfg, agent, map_name, runs, out, json_out, connect, reward.value if reward else None,
                          in_process=in_process, echo=lambda m: console.print(m))
    except (AgentNotFound, ServiceUnavailable, ValueError) as exc:
        _fail(str(exc), 1)
    _print_table(f"daslam eval of {report['agent']} on {map_name}", report["summary"])


def _print_table(title: str, values: dict) -> None:
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in values.items():
        table.add_row(k, f"{v:.3f}" if isinstance(v, float) else str(v))
    Console().print(table)


@app.command("plot-training")
def plot_training(run: Annotated[list[str], typer.Argument(help="LABEL=RUN_DIR[@STEPS][,RUN_DIR...]: a run and its "
                                                                "resumed continuations in order; @STEPS keeps a run's "
                                                                "episodes up to the checkpoint the next one resumed")],
                  out: Annotated[Path, typer.Option(help="PNG to write")] = Path("training.png"),
                  window: Annotated[int, typer.Option(min=1, help="Moving-average window, episodes")] = 50) -> None:
    """Plot episode reward against episode (the paper's Fig. 3) from training runs' Monitor CSVs."""
    from daslam.plots import plot_training as plot_fn

    runs: dict[str, list[tuple[Path, int | None]]] = {}
    for item in run:
        label, _, dirs = item.partition("=")
        if not dirs:
            _fail(f"{item!r}: expected LABEL=RUN_DIR[@STEPS][,RUN_DIR...]")
        files = []
        for d in dirs.split(","):
            folder, _, cut = d.partition("@")
            if cut and not cut.isdigit():
                _fail(f"{d!r}: @STEPS must be a whole number of env steps")
            csv_path = Path(folder) / "monitor.monitor.csv"
            if not csv_path.is_file():
                _fail(f"{label}: no Monitor CSV at {csv_path}")
            files.append((csv_path, int(cut) if cut else None))
        runs[label] = files
    console.print(f"wrote {plot_fn(out, runs, window)}")
