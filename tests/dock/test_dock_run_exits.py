"""`colibri-dock run` against the simulated robot over a pty: every exit (docked, time limit,
refusal, exception, Ctrl-C, SIGTERM, link loss) stops the robot and leaves the drives disabled,
says so in one line, and the next run starts without `robot clear`; bad input stops before the
robot is touched; `sim --json` streams each trial."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from colibri_dock.cli import app
from colibri_dock.robot.faults import FaultConfig
from colibri_dock.robot.sim_server import start_sim_robot

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs POSIX ptys")

MOTION = {"MOVA", "VEL", "HOME"}


@pytest.fixture()
def sim():
    with start_sim_robot("pty") as handle:
        yield handle


def run(url, log, *extra):
    return CliRunner().invoke(app, ["run", "--port", url, "--camera", "sim:3:1", "--perception", "oracle",
                                    "--assume-enabled", "--log", str(log), *extra])


def records(log):
    return [json.loads(line) for line in log.read_text().splitlines()]


def events(log, kind):
    return [r for r in records(log) if r["type"] == "event" and r["kind"] == kind]


def assert_drives_off(res, dev, log=None):
    """The one drives line, the device disabled and at rest, no watchdog."""
    assert res.output.count("drives: stopped and disabled") == 1, res.output
    assert not dev.enabled and not dev.moving() and not dev.watchdog
    if log is not None:
        end = records(log)[-1]
        assert end["type"] == "end" and end["drives_off"] is True


def docking_started(log) -> bool:
    return any(e["detail"] == "done: docking" for e in events(log, "bring_up"))


def test_docked_and_time_limit_leave_the_drives_off_and_the_next_run_starts(sim, tmp_path):
    dev = sim.device
    res = run(sim.url, tmp_path / "a.jsonl", "--home", "--max-time", "3")
    assert res.exit_code == 1 and "stopped: time limit 3.0 s" in res.output, res.output
    assert_drives_off(res, dev, tmp_path / "a.jsonl")
    assert docking_started(tmp_path / "a.jsonl")
    assert dev.watchdog_fires == 0
    res = run(sim.url, tmp_path / "b.jsonl", "--max-time", "40")  # no clear, no --home: it is homed
    assert res.exit_code == 0 and "docked: inserted" in res.output, res.output
    assert_drives_off(res, dev, tmp_path / "b.jsonl")
    link = records(tmp_path / "b.jsonl")[-1]["link"]
    assert link["heartbeat"] == "process" and link["heartbeats"] > 0
    assert link["wire_gaps"]["max_ms"] < 50 and link["wire_gaps_over_50ms"] == 0  # what the device watchdog saw


def test_refusal_never_enables(sim, tmp_path):
    dev = sim.device
    res = run(sim.url, tmp_path / "r.jsonl")  # not homed, no --home
    assert res.exit_code == 1 and "robot not homed: pass --home" in res.output
    assert_drives_off(res, dev)
    verbs = {e[2] for e in dev.executed_log()}
    assert not verbs & MOTION and ("ENA", (1,)) not in {(e[2], e[3]) for e in dev.executed_log()}
    end = records(tmp_path / "r.jsonl")[-1]
    assert end["outcome"] == "refused" and end["drives_off"] is True


@pytest.mark.parametrize("raised, code, outcome", [(RuntimeError("perception exploded"), 1, "error"),
                                                   (KeyboardInterrupt(), 130, "interrupted")])
def test_exception_and_ctrl_c_mid_docking(sim, tmp_path, monkeypatch, raised, code, outcome):
    from colibri_dock.sim.scene import SimScene

    original, calls = SimScene.truth, []

    def failing_truth(self, q, now):
        calls.append(1)
        # mid-docking: once the robot moves (a busy machine acquires later), at the latest at the 300th frame
        if (len(calls) >= 20 and sim.device.moving()) or len(calls) == 300:
            raise raised
        return original(self, q, now)

    monkeypatch.setattr(SimScene, "truth", failing_truth)
    log = tmp_path / "x.jsonl"
    res = run(sim.url, log, "--home", "--max-time", "30")
    assert res.exit_code == code and f"{outcome}:" in res.output, res.output
    assert_drives_off(res, sim.device, log)
    assert any(c["command"]["kind"] == "velocity" for c in records(log) if c["type"] == "cycle")
    assert "Traceback" not in res.output


def test_sigterm_mid_docking(sim, tmp_path):
    log = tmp_path / "t.jsonl"
    cmd = [sys.executable, "-c", "from colibri_dock.cli import app; app()", "run", "--port", sim.url,
           "--camera", "sim:3:1", "--perception", "oracle", "--assume-enabled", "--home", "--log", str(log),
           "--max-time", "60"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    try:
        t_end = time.monotonic() + 60
        while not (log.exists() and docking_started(log)) and time.monotonic() < t_end:
            time.sleep(0.05)
        # docking (on a saturated machine a short run can end soon after it started: signal at once)
        assert proc.poll() is None and sim.device.enabled, proc.poll() is not None and proc.communicate()[1]
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted: SIGTERM" in out and err.count("drives: stopped and disabled") == 1, err
    assert "Traceback" not in err
    dev = sim.device
    assert not dev.enabled and not dev.moving() and not dev.watchdog
    assert records(log)[-1]["outcome"] == "interrupted" and records(log)[-1]["reason"] == "SIGTERM"


def test_link_loss_ends_in_the_device_stop_and_the_next_run_starts_without_clear(tmp_path):
    faults = FaultConfig(link_down_after_s=6.0, link_down_for_s=1.5)  # the cable glitches mid-docking
    with start_sim_robot("pty", faults=faults) as sim:
        dev = sim.device
        res = run(sim.url, tmp_path / "l.jsonl", "--home", "--max-time", "30")
        assert res.exit_code == 1 and "LINK" in res.output, res.output
        assert "drives: NOT confirmed off" in res.output and "watchdog 50 ms" in res.output
        # the model integrates lazily (on each frame it gets and when its server finds the link quiet:
        # on a loaded machine the host's dropped frames can keep the server from both until after
        # the host gave up); the host is gone, so integrating up to now is exact
        dev.advance()
        assert dev.watchdog_fires == 1 and not dev.moving()  # the device stopped itself
        while time.monotonic() - sim.server.channel.t0 < 7.6:  # until the link is back
            time.sleep(0.1)
        res = run(sim.url, tmp_path / "m.jsonl", "--max-time", "2")  # no clear, no --home
        assert "cleared the WATCHDOG stop" in res.output, res.output
        assert res.exit_code == 1 and "stopped: time limit" in res.output
        assert docking_started(tmp_path / "m.jsonl")
        assert_drives_off(res, dev, tmp_path / "m.jsonl")


def _bad_camera(tmp_path, name, K):
    import cv2

    path = tmp_path / f"{name}.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.asarray(K, float))
    fs.write("distortion_coefficients", np.zeros(5))
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.release()
    return path


def test_bad_calibration_or_log_path_stops_before_the_robot_is_touched(sim, tmp_path):
    import cv2

    nan_T = tmp_path / "hand_eye.yaml"
    fs = cv2.FileStorage(str(nan_T), cv2.FILE_STORAGE_WRITE)
    T = np.eye(4)
    T[1, 3] = np.nan
    fs.write("T_tool_cam", T)
    fs.release()
    (tmp_path / "afile").write_text("x")
    nan_f = _bad_camera(tmp_path, "nan_f", [[np.nan, 0, 640], [0, 1000, 360], [0, 0, 1]])
    singular = _bad_camera(tmp_path, "singular", [[1000, 0, 640], [0, 0, 360], [0, 0, 1]])
    cases = [(["--calib", str(nan_f)], "non-finite"), (["--calib", str(singular)], "singular"),
             (["--hand-eye", str(nan_T)], "non-finite"),
             (["--log", str(tmp_path / "afile" / "run.jsonl")], "not a folder")]
    for extra, word in cases:
        args = ["run", "--port", sim.url, "--camera", "sim", "--perception", "oracle", "--assume-enabled",
                "--home", *extra]
        if "--log" not in extra:
            args += ["--log", str(tmp_path / "never.jsonl")]
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 2 and word in res.output and "Traceback" not in res.output, res.output
        assert res.output.count("\n") == 1, res.output
    assert sim.device.frames_valid == 0  # nothing reached the robot
    assert not (tmp_path / "never.jsonl").exists()


def test_sim_json_checked_first_and_streamed_per_trial(tmp_path, monkeypatch):
    (tmp_path / "afile").write_text("x")
    res = CliRunner().invoke(app, ["sim", "--trials", "2", "--json", str(tmp_path / "afile" / "x.json")])
    assert res.exit_code == 2 and "is a file, not a folder" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(app, ["sim", "--trials", "1", "--plots", str(tmp_path / "afile")])
    assert res.exit_code == 2 and "not a folder" in res.output
    import colibri_core.dataset as dataset

    def full_disk(path, obj):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(dataset, "atomic_write_json", full_disk)
    out = tmp_path / "res" / "x.json"
    res = CliRunner().invoke(app, ["sim", "--trials", "2", "--json", str(out)])
    assert res.exit_code == 1 and "No space left" in res.output and "x.trials.jsonl" in res.output
    trials = [json.loads(line) for line in (tmp_path / "res" / "x.trials.jsonl").read_text().splitlines()]
    assert [t["index"] for t in trials] == [0, 1] and all("success" in t for t in trials)
