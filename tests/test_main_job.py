"""The README's first command, run as a user would: the installed ``daslam`` console script."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration


def daslam_script() -> str:
    script = Path(sys.executable).parent / "daslam"
    found = str(script) if script.exists() else shutil.which("daslam")
    assert found, "the daslam console script is not installed next to this Python"
    return found


def test_daslam_run_runs_the_shipped_mc_agent_and_writes_the_map(tmp_path):
    out = tmp_path / "summary.json"
    proc = subprocess.run([daslam_script(), "run", "--seconds", "20", "--out", str(tmp_path / "run"),
                           "--json", str(out)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(out.read_text())
    assert summary["map"] == "env2" and summary["agent"].endswith("mc.zip")
    assert summary["path_length_m"] > 0.1 and 0.0 < summary["completeness"] <= 1.0
    assert "completeness" in proc.stdout  # the metrics table is printed
    assert Path(summary["png"]).stat().st_size > 10_000  # the map with the trajectory
    assert (tmp_path / "run" / "config.yaml").exists()  # the resolved config is in the run folder


def test_daslam_drive_runs_the_simulator_alone(tmp_path):
    out = tmp_path / "summary.json"
    proc = subprocess.run([daslam_script(), "drive", "--seconds", "10", "--out", str(tmp_path / "run"),
                           "--json", str(out)], capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(out.read_text())
    assert summary["steps"] >= 1 and summary["path_length_m"] > 0.1
    logs = sorted(p.name for p in (tmp_path / "run").glob("*.log"))
    assert logs == ["router.log", "sim-w0.log"]
