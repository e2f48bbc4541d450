"""Every ``daslam`` command answers ``--help``; bad arguments give a clear message and a non-zero exit."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import typer
from typer.testing import CliRunner

from daslam.cli import app

COMMANDS = sorted(typer.main.get_command(app).commands)
runner = CliRunner()


def test_the_agent_commands_exist():
    assert {"up", "status", "down", "train", "eval", "run", "sim", "slam", "router"} <= set(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_help(command):
    res = runner.invoke(app, [command, "--help"])
    assert res.exit_code == 0, res.output
    assert "Usage" in res.output and command in res.output


@pytest.mark.parametrize("command", COMMANDS)
def test_unknown_option_is_refused(command):
    res = runner.invoke(app, [command, "--no-such-option"])
    assert res.exit_code == 2
    assert "No such option" in res.output


@pytest.mark.parametrize("args, words", [
    (["train", "--reward", "xx"], "'xx' is not one of"),
    (["train", "--steps", "0"], "--steps"),
    (["train", "--worlds", "0"], "--worlds"),
    (["train", "--resume", "/no/such/ckpt.zip"], "does not exist"),
    (["train", "--set", "train.worlds=-3", "--steps", "1"], "train.worlds"),
    (["eval", "--runs", "0"], "--runs"),
    (["eval", "--reward", "zz"], "'zz' is not one of"),
    (["eval", "--set", "nonsense"], "expected section.field=value"),
    (["up", "--worlds", "0"], "--worlds"),
    (["up", "--worlds", "two"], "valid integer"),
    (["down", "--timeout", "0"], "--timeout"),
])
def test_bad_arguments_give_a_clear_message(args, words):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert words in plain(res.output), res.output


def plain(text: str) -> str:
    """The message without rich's box and line wrapping."""
    return " ".join(text.translate({ord(c): " " for c in "│╭╮╰╯─"}).split())


def test_the_installed_entry_point_runs():
    res = subprocess.run([sys.executable, "-m", "daslam", "--help"], capture_output=True, text=True, timeout=60,
                         env={**os.environ})
    assert res.returncode == 0 and "train" in res.stdout and "eval" in res.stdout
