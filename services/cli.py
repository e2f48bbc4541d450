"""The ``daslam`` command line."""

from __future__ import annotations

import json
import logging
import os
import sys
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
@app.command()
def run(config: ConfigOpt = None, set_: SetOpt = None,
        map_name: Annotated[str, typer.Option("--map", help="Built-in map name or map_server YAML")] = "env2",
        seconds: Annotated[float, typer.Option(help="Simulated seconds to drive")] = 20.0,
        seed: Annotated[int, typer.Option(help="Seed of the episode")] = 0,
        out: Annotated[Optional[Path], typer.Option(help="Run folder (default runs/run-<time>)")] = None,
        json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the summary as JSON")] = None) -> None:
    """The main job: start a router and a world, drive the robot, print what it saw, stop everything."""
    from daslam.agent.demo import drive_demo

    _logging("WARNING")
    cfg = resolve(config, sets=set_)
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
        table.add_row(k, f"{v:.4f}" if isinstance(v, float) else str(v))
    Console().print(table)


@app.command()
def bench(quick: Annotated[bool, typer.Option(help="Shorter runs")] = False,
          json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the figures as JSON")] = None,
          config: ConfigOpt = None, set_: SetOpt = None) -> None:
    """Measure the pipeline's parts and print a table (see docs/performance.md)."""
    from daslam import bench as bench_mod

    _logging("WARNING")
    cfg = resolve(config, sets=set_)
    figures: dict = {}
    figures.update(bench_mod.codec())
    figures.update(bench_mod.sim_step(cfg, steps=2000 if quick else 10000))
    table = Table(title="daslam bench")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for k, v in figures.items():
        table.add_row(k, f"{v:.3f}" if isinstance(v, float) else str(v))
    Console().print(table)
    if json_out:
        json_out.write_text(json.dumps(figures, indent=2))
