"""Shared fixtures: real router and service processes on a per-test port, torn down with escalating signals."""

from __future__ import annotations

from pathlib import Path

import pytest

from daslam.launch import Launch, free_endpoint
from daslam.shared import config as config_mod
from daslam.shared.transport import open_session

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_data(*parts: str) -> Path:
    """A file of ../shared/data, or skip the test saying it is absent (it is present on CI)."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent: ../shared/data is not beside this checkout")
    return path


@pytest.fixture()
def cfg():
    return config_mod.load(overrides={"zenoh": {"router_endpoint": free_endpoint(), "wait_timeout_s": 30.0}},
                           environ={})


@pytest.fixture()
def launch(cfg, tmp_path):
    """A Launch with a running router; tests add services. Everything is stopped at teardown."""
    with Launch(cfg, tmp_path / "run") as ln:
        ln.router()
        ln.wait_ready()
        yield ln


@pytest.fixture()
def session(launch):
    s = open_session(launch.endpoint)
    yield s
    s.close()
