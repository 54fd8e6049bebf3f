"""`colibri-dock robot status|home|move|stop|estop|clear|raw` against the simulated robot (TCP, 127.0.0.1)."""

import json
import signal
import subprocess
import sys
import time

import pytest
from typer.testing import CliRunner

from colibri_dock.cli import app
from colibri_dock.robot.sim_server import start_sim_robot

runner = CliRunner()


@pytest.fixture()
def sim():
    with start_sim_robot("tcp") as handle:
        yield handle


def run(*args):
    return runner.invoke(app, list(args))


def test_bring_up_sequence(sim):
    url = sim.url
    res = run("robot", "status", "--port", url)
    assert res.exit_code == 0 and "not homed" in res.output and "protocol 1.0" in res.output
    assert "watchdog: 50 ms" in res.output  # set by the host on connect
    res = run("robot", "move", "--port", url, "--x", "1")
    assert res.exit_code == 1 and "not_ready" in res.output and "not homed" in res.output and "robot home" in res.output
    assert "drives: stopped and disabled" in res.output
    res = run("robot", "home", "--port", url)
    assert res.exit_code == 0 and "homed: q" in res.output and "drives: stopped and disabled" in res.output
    res = run("robot", "move", "--port", url, "--x", "1.5", "--a-deg", "2", "--speed", "2")
    assert res.exit_code == 0 and "x 1.500000" in res.output and "a 1.9999" in res.output  # 5 urad encoder
    res = run("robot", "move", "--port", url, "--z", "0.5", "--relative")
    assert res.exit_code == 0 and "x 1.500000" in res.output and "z 0.500000" in res.output
    st = json.loads(run("robot", "status", "--port", url, "--json").stdout)
    assert st["homed"] and not st["enabled"] and st["q_mm_deg"]["z"] == pytest.approx(0.5)  # drives left disabled
    assert not sim.device.watchdog  # the commands disabled the drives before exiting
    assert run("robot", "raw", "WDG?", "--port", url).output.strip() == "OK 50"
    assert run("robot", "stop", "--port", url).exit_code == 0


def test_every_bench_move_goes_through_the_safety_layer(sim):
    """Fault injection on `robot move`: a target outside the soft limits, a speed above the cap, an
    unknown axis value: refused (one line) before a MOVA reaches the robot; moves run at the
    safety layer's guarded speed."""
    url = sim.url
    assert run("robot", "home", "--port", url).exit_code == 0
    n = sim.device.executed_count

    def movas():
        return [e for e in sim.device.executed_log() if e[2] == "MOVA"]

    for args, check in ((["--x", "14.8"], "workspace"), (["--x", "99"], "workspace"),  # soft limit 14.5
                        (["--a-deg", "28"], "workspace"), (["--x", "1", "--speed", "6"], "velocity")):
        res = run("robot", "move", "--port", url, *args)
        assert res.exit_code == 1 and f"safety: {check}" in res.output and "Traceback" not in res.output, res.output
        assert "drives: stopped and disabled" in res.output
    res = run("robot", "move", "--port", url, "--x", "nan")
    assert res.exit_code == 2 and "finite" in res.output
    assert not movas() and sim.device.executed_count > n  # nothing moved; the refusals still stopped the robot
    res = run("robot", "move", "--port", url, "--x", "0.5")
    assert res.exit_code == 0
    (mova,) = movas()
    assert mova[3][5] == 2_000_000  # VMAX nm/s: guarded_move_speed_mm_s (2 mm/s), not the robot's full speed
    assert not sim.device.enabled


def test_robot_raw_refuses_motion_and_bad_frames_in_one_line(sim):
    url = sim.url
    for request in ("MOVA 1 2", "VEL 0 0 0 0 0 10", "HOME", "ENA 1"):
        res = run("robot", "raw", request, "--port", url)
        assert res.exit_code == 2 and res.output.count("\n") == 1 and "outside the safety layer" in res.output, request
        assert "Traceback" not in res.output
    res = run("robot", "raw", "MOVA", "1", "2", "--port", url)
    assert res.exit_code == 2 and "robot move" in res.output
    res = run("robot", "raw", "FOO*", "--port", url)
    assert res.exit_code == 2 and "unknown verb" in res.output
    res = run("robot", "raw", "WDG 7", "--port", url)  # reaches the device: its one-line error
    assert res.exit_code == 1 and "BADARG" in res.output and "Traceback" not in res.output
    assert run("robot", "raw", "ENA 0", "--port", url).output.strip() == "OK"
    assert not any(e[2] in ("MOVA", "VEL", "HOME") for e in sim.device.executed_log())


def test_estop_and_clear(sim):
    url = sim.url
    assert run("robot", "home", "--port", url).exit_code == 0
    res = run("robot", "estop", "--port", url)
    assert res.exit_code == 0 and "latched" in res.output
    assert json.loads(run("robot", "status", "--port", url, "--json").output)["estop"]
    res = run("robot", "move", "--port", url, "--x", "1")
    assert res.exit_code == 1 and "FAULT" in res.output and "ESTOP" in res.output and "robot clear" in res.output
    assert run("robot", "clear", "--port", url).exit_code == 0
    st = json.loads(run("robot", "status", "--port", url, "--json").output)
    assert not st["estop"] and not st["homed"]
    assert run("robot", "home", "--port", url).exit_code == 0


def test_bad_port_and_bad_arguments_are_one_line_errors():
    res = run("robot", "status", "--port", "/dev/colibri-does-not-exist")
    assert res.exit_code == 1 and res.output.startswith("error:") and "Traceback" not in res.output
    with start_sim_robot("pty") as sim:
        res = run("robot", "move", "--port", sim.url)
        assert res.exit_code == 2 and "at least one" in res.output
        res = run("robot", "raw", "WDG", "abc", "--port", sim.url)
        assert res.exit_code == 2 and "not an integer" in res.output


def test_a_stall_during_a_bench_move_is_one_line_and_leaves_the_drives_off():
    from colibri_dock.robot.faults import FaultConfig

    with start_sim_robot("pty", faults=FaultConfig(stall_axis="x", stall_after_s=0.0)) as sim:
        assert run("robot", "home", "--port", sim.url).exit_code == 0  # homing in place: x does not move
        res = run("robot", "move", "--port", sim.url, "--x", "1")
        assert res.exit_code == 1 and "robot_fault" in res.output and "STALL_X" in res.output
        assert "drives: stopped and disabled" in res.output and "Traceback" not in res.output
        assert not sim.device.enabled and not sim.device.moving()


@pytest.mark.parametrize("sig, name", [(signal.SIGTERM, "SIGTERM"), (signal.SIGINT, "Ctrl-C")])
def test_signals_during_a_bench_move_stop_it_and_disable_the_drives(sig, name):
    with start_sim_robot("pty") as sim:
        assert run("robot", "home", "--port", sim.url).exit_code == 0
        cmd = [sys.executable, "-c", "from colibri_dock.cli import app; app()", "robot", "move", "--port", sim.url,
               "--x", "3", "--speed", "0.5"]
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            t_end = time.monotonic() + 60
            while not (sim.device.moving() and sim.device.actual_q()[0] > 0.1) and time.monotonic() < t_end:
                time.sleep(0.05)
            proc.send_signal(sig)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 130 and f"interrupted ({name})" in err, err
        assert err.count("drives: stopped and disabled") == 1 and "Traceback" not in err
        dev = sim.device
        assert not dev.enabled and not dev.moving() and 0.1 < dev.actual_q()[0] < 2.9
