"""Recording with Rerun: off by default, one .rrd per service of a run, read back with the Rerun SDK.

The recordings are read with ``rr.chunk.RrdReader(path).stream()`` (through daslam.replay), never by grepping bytes.
"""

from __future__ import annotations

import json
import math
import os
import signal

import numpy as np
import pytest
import rerun as rr
from typer.testing import CliRunner

from daslam import replay
from daslam.agent.world_client import WorldClient
from daslam.cli import app
from daslam.launch import Launch
from daslam.shared import entities as ent
from daslam.shared import recording
from daslam.shared.transport import open_session

W = "w0"
SIM_ENTITIES = {ent.pose(W, ent.TRUTH), ent.trajectory(W, ent.TRUTH), ent.scan(W), ent.action(W, ent.ACTION_VW)}
SLAM_ENTITIES = {ent.pose(W, ent.ESTIMATE), ent.trajectory(W, ent.ESTIMATE), ent.grid(W), ent.graph_nodes(W),
                 ent.graph_edges(W), ent.graph_loops(W), ent.metric(W, ent.COMPLETENESS), ent.metric(W, ent.ENTROPY),
                 ent.metric(W, ent.D_OPT)}


def test_recording_is_off_by_default_and_a_no_op(cfg, tmp_path):
    assert cfg.record.enabled is False
    rec = recording.open_recorder(cfg, ent.SIM)
    assert isinstance(rec, recording.NullRecorder) and not rec.enabled and not rec
    rec.set_time(0.1, 1, 1)
    rec.pose(ent.TRUTH, 0.0, 0.0, 0.0)
    rec.scan(np.zeros((3, 2)))
    assert rec.due("grid") is False
    rec.close()
    assert not list(tmp_path.rglob("*.rrd"))


def test_timelines_continue_over_episodes_and_close_flushes(cfg, tmp_path):
    rcfg = recording.enable(cfg, tmp_path / "run")
    with recording.open_recorder(rcfg, ent.SIM) as rec:
        for episode, n in ((1, 5), (2, 3)):
            for seq in range(n):
                rec.set_time(0.1 * seq, seq, episode)
                rec.pose(ent.TRUTH, float(seq), 0.0, 0.0)
                rec.scalar(ent.REWARD, -1.0)
    path = tmp_path / "run" / f"{ent.SIM}-{W}.rrd"
    (entry,) = rr.chunk.RrdReader(path).recordings()
    assert entry.recording_id == rcfg.record.recording_id and entry.application_id == "daslam"
    t, steps, poses = replay.read(path, ent.pose(W, ent.TRUTH), "Arrows3D:origins")
    assert steps.tolist() == [0, 1, 2, 3, 4, 5, 6, 7]  # episode 2 goes on after episode 1's last step
    # episode 2 starts one control period after episode 1 ended: one timeline for the whole run
    assert np.allclose(t, [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
    assert [p[0][0] for p in poses] == [0, 1, 2, 3, 4, 0, 1, 2]
    assert len(replay.read(path, ent.metric(W, ent.REWARD), "Scalars:scalars")[2]) == 8
    # the trajectory pending at close was written: the last one holds episode 2's three poses
    assert len(replay.latest(path, ent.trajectory(W, ent.TRUTH), "LineStrips3D:strips")[0]) == 3


def _drive(client: WorldClient, steps: int) -> list:
    outs = []
    for i in range(steps):
        out = client.step(*((0.05, 0.3) if i % 30 < 8 else (0.3, 0.0)))
        outs.append(out)
        if out.frame.collided:
            break
    return outs


@pytest.mark.integration
def test_recorded_lockstep_run_reads_back_and_a_sigtermed_service_file_is_complete(cfg, tmp_path):
    run_dir = tmp_path / "run"
    rcfg = recording.enable(cfg, run_dir)
    with Launch(rcfg, run_dir) as launch:
        launch.router()
        sim, slam = launch.service("sim"), launch.service("slam")
        launch.wait_ready()
        with open_session(rcfg.zenoh.router_endpoint) as session:
            client = WorldClient(session, rcfg.world, with_slam=True, timeout_s=20.0)
            try:
                client.wait_ready()
                client.reset("env1", seed=2, start_index=0)
                first = _drive(client, 30)
                client.reset("env1", seed=3, start_index=1)
                second = _drive(client, 10)
            finally:
                client.close()
        # SIGTERM one service directly: it must stop its loop and flush its recording on the way out
        os.killpg(slam.popen.pid, signal.SIGTERM)
        assert slam.popen.wait(15) == 0
        codes = launch.stop()
    assert codes["sim-w0"] == 0, codes

    frames = len(first) + 1 + len(second) + 1  # every step plus each reset's first frame
    last_step = len(first) + 1 + len(second)  # step 0 .. frames - 1 on the run's `step` timeline
    summary = replay.summarize(run_dir)
    assert set(summary["files"]) == {"sim-w0.rrd", "slam-w0.rrd"}
    assert summary["recording_ids"] == [rcfg.record.recording_id]  # one recording for the whole run
    sim_entities = summary["files"]["sim-w0.rrd"]["entities"]
    slam_entities = summary["files"]["slam-w0.rrd"]["entities"]
    assert SIM_ENTITIES <= set(sim_entities), set(sim_entities)
    assert SLAM_ENTITIES <= set(slam_entities), set(slam_entities)
    assert all(e.startswith(f"/{W}") for e in [*sim_entities, *slam_entities])

    # counts: one scan and one true pose per frame (sim), one estimated pose per frame (the SIGTERMed slam)
    sim_file, slam_file = run_dir / "sim-w0.rrd", run_dir / "slam-w0.rrd"
    t_scan, s_scan, scans = replay.read(sim_file, ent.scan(W), "Points3D:positions")
    assert len(scans) == frames and s_scan.tolist() == list(range(frames))
    assert all(len(s) > 50 for s in scans)
    _, _, truths = replay.read(sim_file, ent.pose(W, ent.TRUTH), "Arrows3D:origins")
    t_est, s_est, estimates = replay.read(slam_file, ent.pose(W, ent.ESTIMATE), "Arrows3D:origins")
    assert len(truths) == len(estimates) == frames
    assert s_est.tolist() == s_scan.tolist() and np.allclose(t_est, t_scan)  # both services on one timeline

    # time range: sim_time goes on over the two episodes, one control period between them
    period = rcfg.sim.control_period_s
    expect_t = (len(first) + 1 + len(second)) * period
    for entities in (sim_entities, slam_entities):
        tr = entities[ent.pose(W, ent.TRUTH if entities is sim_entities else ent.ESTIMATE)]["time_range"]
        assert tr[ent.STEP] == (0, last_step)
        assert tr[ent.SIM_TIME][0] == 0 and math.isclose(tr[ent.SIM_TIME][1], expect_t, abs_tol=1e-6)
        assert tr[ent.EPISODE] == (1, 2)

    # values: the last recorded true pose is the last Truth the client got; the scan is in the map frame near it
    last = second[-1].truth
    assert np.allclose(truths[-1][0][:2], (last.x_m, last.y_m), atol=1e-5)
    pts = np.asarray(scans[-1])[:, :2]
    assert np.linalg.norm(pts - (last.x_m, last.y_m), axis=1).max() <= rcfg.sim.lidar.range_max_m + 0.1
    est_last = second[-1].state
    assert np.allclose(estimates[-1][0][:2], (est_last.x_m, est_last.y_m), atol=1e-5)
    grids = replay.read(slam_file, ent.grid(W), "GridMap:data")[2]
    assert 2 <= len(grids) <= frames  # rate-limited
    _, _, completeness = replay.read(slam_file, ent.metric(W, ent.COMPLETENESS), "Scalars:scalars")
    assert math.isclose(completeness[-1][0], est_last.completeness, rel_tol=1e-9)

    # the CLI: a headless summary, JSON, a rendered picture and the viewer command on both files
    result = CliRunner().invoke(app, ["replay", str(run_dir), "--summary", "--json", str(tmp_path / "s.json"),
                                      "--render", str(tmp_path / "replay.png"), "--print-command"])
    assert result.exit_code == 0, result.output
    assert "sim-w0.rrd" in result.output and ent.scan(W) in result.output
    assert json.loads((tmp_path / "s.json").read_text())["recording_ids"] == [rcfg.record.recording_id]
    assert 10_000 < (tmp_path / "replay.png").stat().st_size < 400_000
    assert str(sim_file) in result.output and str(slam_file) in result.output and "replay.rbl" in result.output
    assert rr.chunk.RrdReader(run_dir / "replay.rbl").blueprints()


@pytest.mark.integration
def test_drive_record_flag_writes_the_sim_recording(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["drive", "--map", "env1", "--seconds", "1", "--out", str(out), "--record"])
    assert result.exit_code == 0, result.output
    summary = replay.summarize(out)
    assert list(summary["files"]) == ["sim-w0.rrd"]  # `drive` runs the sim alone
    tr = summary["files"]["sim-w0.rrd"]["entities"][ent.scan(W)]["time_range"]
    assert tr[ent.STEP] == (0, 10)


def test_replay_of_a_folder_without_recordings_fails_clearly(tmp_path):
    result = CliRunner().invoke(app, ["replay", str(tmp_path), "--summary"])
    assert result.exit_code == 1 and "no .rrd recordings" in " ".join(result.output.split())


@pytest.mark.integration
@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # a streamed-and-saved file has none: fine for reading
def test_connect_viewer_streams_to_a_running_viewer(cfg, tmp_path):
    """``record.connect_viewer`` streams over gRPC; a headless ``rerun --save`` receiver stands in for the viewer."""
    import subprocess
    import time

    from daslam.launch import free_endpoint

    port = int(free_endpoint().rsplit(":", 1)[1])
    saved, log = tmp_path / "viewer.rrd", tmp_path / "viewer.log"
    with open(log, "wb") as out:
        viewer = subprocess.Popen(replay.viewer_executable() + ["--port", str(port), "--save", str(saved)],
                                  stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while "Saving incoming" not in log.read_text(errors="replace"):
            assert viewer.poll() is None and time.monotonic() < deadline, log.read_text(errors="replace")
            time.sleep(0.05)  # polling the receiver's log for readiness, with a deadline
        rcfg = recording.from_flags(cfg, False, f"rerun+http://127.0.0.1:{port}/proxy", None)
        with recording.open_recorder(rcfg, ent.SIM) as rec:
            for seq in range(25):
                rec.set_time(0.1 * seq, seq, 1)
                rec.scan(np.random.default_rng(seq).uniform(-1, 1, (40, 2)))
        def scans_received() -> int:
            try:  # the receiver is still writing the file: a torn tail reads as "not yet"
                return len(replay.read(saved, ent.scan(W), "Points3D:positions")[2]) if saved.exists() else 0
            except Exception:  # noqa: BLE001
                return 0

        deadline = time.monotonic() + 30
        while scans_received() < 25:
            assert time.monotonic() < deadline, "the viewer did not receive the 25 scans"
            time.sleep(0.1)
    finally:
        viewer.send_signal(signal.SIGINT)
        try:
            viewer.wait(10)
        except subprocess.TimeoutExpired:
            viewer.kill()
            viewer.wait(5)
    assert not list(tmp_path.glob("sim-*.rrd"))  # streamed instead of files
