"""`colibri-dock robot status|home|move|stop|estop|clear|raw` against the simulated robot (TCP, 127.0.0.1)."""

import json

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
    res = run("robot", "move", "--port", url, "--x", "1")
    assert res.exit_code == 1 and "NOTHOMED" in res.output and "robot home" in res.output
    res = run("robot", "home", "--port", url)
    assert res.exit_code == 0 and res.output.startswith("homed")
    res = run("robot", "move", "--port", url, "--x", "1.5", "--a-deg", "2", "--speed", "2")
    assert res.exit_code == 0 and "x 1.500000" in res.output and "a 1.9999" in res.output  # 5 urad encoder
    res = run("robot", "move", "--port", url, "--z", "0.5", "--relative")
    assert res.exit_code == 0 and "x 1.500000" in res.output and "z 0.500000" in res.output
    st = json.loads(run("robot", "status", "--port", url, "--json").output)
    assert st["homed"] and not st["enabled"] and st["q_mm_deg"]["z"] == pytest.approx(0.5)  # drives left disabled
    assert not sim.device.watchdog  # the commands disabled the drives before exiting
    res = run("robot", "move", "--port", url, "--x", "99")
    assert res.exit_code == 1 and "LIMIT" in res.output
    assert run("robot", "raw", "WDG?", "--port", url).output.strip() == "OK 200"
    assert run("robot", "stop", "--port", url).exit_code == 0


def test_estop_and_clear(sim):
    url = sim.url
    assert run("robot", "home", "--port", url).exit_code == 0
    res = run("robot", "estop", "--port", url)
    assert res.exit_code == 0 and "latched" in res.output
    assert json.loads(run("robot", "status", "--port", url, "--json").output)["estop"]
    res = run("robot", "move", "--port", url, "--x", "1")
    assert res.exit_code == 1 and "FAULT" in res.output and "robot clear" in res.output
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
