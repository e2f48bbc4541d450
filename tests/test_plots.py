"""The training-curve plot (the paper's Fig. 3) from Monitor CSVs, and its CLI."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from daslam.cli import app
from daslam.plots import monitor_rewards


def write_monitor(folder, rewards, lengths):
    folder.mkdir(parents=True, exist_ok=True)
    lines = [f"#{json.dumps({'t_start': 0.0, 'env_id': None})}", "r,l,t,completeness,path_length_m"]
    lines += [f"{r},{n},{i + 1.0},0.5,1.0" for i, (r, n) in enumerate(zip(rewards, lengths))]
    (folder / "monitor.monitor.csv").write_text("\n".join(lines) + "\n")


def test_a_resumed_runs_abandoned_episodes_are_cut(tmp_path):
    write_monitor(tmp_path / "a", [1, 2, 3, 4], [400, 400, 400, 400])
    np.testing.assert_array_equal(monitor_rewards(tmp_path / "a" / "monitor.monitor.csv", 1000), [1, 2])
    np.testing.assert_array_equal(monitor_rewards(tmp_path / "a" / "monitor.monitor.csv"), [1, 2, 3, 4])


def test_plot_training_cli_writes_the_curve_and_names_bad_input(tmp_path):
    write_monitor(tmp_path / "a", np.linspace(-80, 50, 120), [300] * 120)
    write_monitor(tmp_path / "b", np.linspace(50, 70, 60), [500] * 60)
    out = tmp_path / "curve.png"
    res = CliRunner().invoke(app, ["plot-training", f"MC={tmp_path / 'a'}@30000,{tmp_path / 'b'}", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.stat().st_size > 10_000
    bad = CliRunner().invoke(app, ["plot-training", f"MC={tmp_path / 'missing'}", "--out", str(out)])
    assert bad.exit_code != 0 and "no Monitor CSV" in bad.output
    bad = CliRunner().invoke(app, ["plot-training", f"MC={tmp_path / 'a'}@many"])
    assert bad.exit_code != 0 and "whole number" in bad.output
