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


def test_daslam_run_drives_the_robot_and_reports(tmp_path):
    out = tmp_path / "summary.json"
    proc = subprocess.run([daslam_script(), "run", "--seconds", "10", "--out", str(tmp_path / "run"),
                           "--json", str(out)], capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(out.read_text())
    assert summary["steps"] >= 1 and summary["path_length_m"] > 0.1
    assert "path_length_m" in proc.stdout  # the table is printed
    assert (tmp_path / "run" / "config.yaml").exists()  # the resolved config is in the run folder
    logs = sorted(p.name for p in (tmp_path / "run").glob("*.log"))
    assert logs == ["router.log", "sim-w0.log"]
