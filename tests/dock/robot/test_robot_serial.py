"""The serial driver against the simulated robot over a real pty (os.openpty) and TCP on 127.0.0.1,
in a server thread and as the `colibri-dock sim-robot` process."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import serial

from colibri_dock.robot import protocol as P  # noqa: N812
from colibri_dock.robot.base import RobotError
from colibri_dock.robot.client import LinkConfig
from colibri_dock.robot.faults import FaultConfig
from colibri_dock.robot.serial_robot import SerialRobot
from colibri_dock.robot.sim_server import start_sim_robot

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs POSIX ptys")


def exercise(robot: SerialRobot) -> None:
    info = robot.identify()
    assert info.protocol == "1.0" and info.model == "colibri-sim-5dof"
    robot.enable(True)
    robot.home(timeout_s=10)
    target = np.array([0.5, -0.25, 0.4, 0.01, -0.02])
    robot.move_to(target)
    st = robot.wait_idle(timeout_s=10)
    assert np.allclose(st.q, target, atol=1e-4) and st.ok_to_move
    assert np.allclose(robot.tool_pose(), robot.kinematics.forward(st.q))
    robot.velocity(np.array([0.0, 0.0, 0.5, 0.0, 0.0]), 0.1)
    time.sleep(0.25)
    st = robot.wait_idle(timeout_s=5)
    assert st.q[2] > target[2] + 0.02
    lims = robot.limits()
    assert lims["q_max"][0] == pytest.approx(15.0) and lims["v_translation"] == pytest.approx(4.0)


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_driver_against_sim_robot_thread(transport):
    with start_sim_robot(transport) as sim:
        assert sim.url.startswith("/dev/") if transport == "pty" else sim.url.startswith("socket://127.0.0.1:")
        robot = SerialRobot(sim.url)
        try:
            robot.connect()
            exercise(robot)
            assert robot.link_stats()["heartbeats"] >= 1  # the link process pinged while we waited
        finally:
            robot.close()


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_driver_against_sim_robot_process(transport):
    sim = start_sim_robot(transport, in_thread=False)
    try:
        robot = SerialRobot(sim.url)
        robot.connect()
        exercise(robot)
        robot.close()
    finally:
        sim.stop()
    assert sim.process.returncode == 0  # SIGTERM: clean exit


def test_sim_robot_cli_prints_address_first_and_exits_cleanly_on_sigint():
    cmd = [sys.executable, "-c", "from colibri_dock.cli import app; app()", "sim-robot", "--tcp", "127.0.0.1:0",
           "--drop", "0.1", "--seed", "4"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        assert url.startswith("socket://127.0.0.1:")
        port = serial.serial_for_url(url, timeout=0.5)
        port.write(P.encode_request(5, "ID?"))
        reply = None
        for _ in range(20):  # --drop 0.1: retry by hand with the same SEQ
            line = port.readline()
            if line:
                reply = P.parse_reply(line)
                break
            port.write(P.encode_request(5, "ID?"))
        port.close()
        assert reply is not None and reply.ok and reply.values[2] == "1.0"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0 and "stopped after" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_sim_robot_cli_bad_flags_one_line():
    cmd = [sys.executable, "-c", "from colibri_dock.cli import app; app()", "sim-robot", "--tcp", "nonsense"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.strip().startswith("error: --tcp") and "Traceback" not in res.stderr
    res = subprocess.run(cmd[:4] + ["--drop", "1.5"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "drop_p" in res.stderr and "Traceback" not in res.stderr


def test_retry_with_same_seq_over_pty_executes_once():
    with start_sim_robot("pty") as sim:
        port = serial.serial_for_url(sim.url, timeout=1.0)
        try:
            for seq, verb, args in [(0, "WDG", [2000]), (1, "ENA", [1]), (2, "HOME", [])]:
                port.write(P.encode_request(seq, verb, args))
                assert P.parse_reply(port.readline()).ok
            time.sleep(0.3)
            port.write(P.encode_request(3, "PING"))
            port.readline()
            frame = P.encode_request(4, "MOVA", [200_000, 0, 0, 0, 0, 0])
            port.write(frame)
            r1 = port.readline()
            port.write(frame)  # the host "missed" the reply and retries with the same SEQ
            r2 = port.readline()
            port.write(b">4 MOVA 200000 0 0 0 0 0*0000\n")  # bad CRC: dropped silently
            port.write(P.encode_request(5, "PING"))
            r3 = port.readline()
            assert r1 == r2 and P.parse_reply(r1).ok
            assert P.parse_reply(r3).seq == 5  # no reply to the bad frame came first
            assert [e[2] for e in sim.device.executed_log()].count("MOVA") == 1
            assert sim.device.cache_hits == 1 and sim.device.frames_dropped == 1
        finally:
            port.close()


def test_watchdog_fires_when_the_host_hangs_or_dies_not_while_it_is_busy():
    """The link process pings while the host is alive; it stops after host_silence_ms without a
    frame from the host (a hung host), and exits with the host: the device watchdog stops the robot."""
    with start_sim_robot("pty") as sim:
        robot = SerialRobot(sim.url, link=LinkConfig(host_silence_ms=400))
        robot.connect()
        assert robot.heartbeat_mode == "process" and robot.link_stats()["heartbeat"] == "process"
        robot.enable(True)
        robot.home(timeout_s=10)
        time.sleep(0.3)  # only the link process talks: no watchdog
        assert not robot.state().watchdog
        robot.velocity(np.array([0.3, 0, 0, 0, 0]), 0.1)
        time.sleep(0.8)  # the host "hangs": 400 ms later the link process stops pinging
        st = robot.state()
        assert st.watchdog and st.fault and st.fault_reason == "WATCHDOG" and not st.moving
        assert robot.link_stats()["heartbeats"] >= 10
        robot.clear()  # a watchdog stop keeps the homing
        robot.enable(True)
        robot.move_to(np.array([0.2, 0, 0, 0, 0]))
        assert robot.wait_idle(timeout_s=5).q[0] == pytest.approx(0.2)
        robot.client.link.sock.close()  # the host dies without a word
        time.sleep(0.3)
        assert sim.device.watchdog and sim.device.fault_reason == "WATCHDOG" and not sim.device.moving()
        robot.close()


def test_heartbeat_thread_mode_and_its_quiet_host():
    with start_sim_robot("pty") as sim:
        robot = SerialRobot(sim.url, link=LinkConfig(heartbeat="thread"))
        robot.connect()
        robot.enable(True)
        robot.home(timeout_s=10)
        time.sleep(0.3)
        assert not robot.state().watchdog and robot.heartbeats >= 1
        robot._hb_stop.set()  # the host goes quiet (as if the process hung)
        robot._hb_thread.join()
        time.sleep(0.3)
        st = robot.state()
        assert st.watchdog and st.fault_reason == "WATCHDOG"
        robot.close()


def test_estop_latches_until_clear_and_home_over_pty():
    with start_sim_robot("tcp") as sim:
        robot = SerialRobot(sim.url)
        robot.connect()
        robot.enable(True)
        robot.home(timeout_s=10)
        robot.estop()
        st = robot.state()
        assert st.estop and st.fault and not st.enabled
        for fn in (lambda: robot.enable(True), robot.home):
            with pytest.raises(RobotError) as exc:
                fn()
            assert exc.value.code == "FAULT"
        robot.clear()
        robot.enable(True)
        with pytest.raises(RobotError) as exc:
            robot.move_to(np.zeros(5))
        assert exc.value.code == "NOTHOMED"
        robot.home(timeout_s=10)
        robot.move_to(np.array([0.1, 0, 0, 0, 0]))
        assert robot.wait_idle(timeout_s=5).q[0] == pytest.approx(0.1)
        robot.close()


def test_link_loss_becomes_fault():
    sim = start_sim_robot("pty")
    robot = SerialRobot(sim.url)  # 20 ms x 7 attempts: link lost after ~140 ms
    try:
        robot.connect()
        robot.enable(True)
        sim.stop()  # the cable is pulled
        time.sleep(0.1)
        t0 = time.monotonic()
        with pytest.raises(RobotError) as exc:
            robot.move_to(np.zeros(5))
        assert exc.value.code == "LINK"
        assert time.monotonic() - t0 < 2.0
        st = robot.state()
        assert st.fault and st.fault_reason.startswith("LINK") and not st.ok_to_move
        with pytest.raises(RobotError) as exc:
            robot.stop()
        assert exc.value.code == "LINK"
    finally:
        robot.close()
        sim.stop()


def test_fault_injection_over_a_real_pty():
    faults = FaultConfig(drop_p=0.04, corrupt_p=0.04, delay_ms=55.0, seed=11)
    with start_sim_robot("pty", faults=faults) as sim:
        robot = SerialRobot(sim.url, heartbeat_s=None, link_loss_after=10_000)
        dev = sim.device
        sent, outcome = {}, {}
        orig = None
        try:
            robot.connect()
            orig = robot.client.request

            def recording(verb, *args, **kw):
                try:
                    return orig(verb, *args, **kw)
                finally:
                    sent[robot.client.last_request_seq] = (verb, tuple(int(a) for a in args))

            robot.client.request = recording
            n_before = dev.executed_count
            for _ in range(5):
                try:
                    robot.set_watchdog(2.0)
                    robot.enable(True)
                    robot.home(timeout_s=10)
                    break
                except RobotError:
                    continue
            rng = np.random.default_rng(1)
            kin = robot.kinematics
            for i in range(300):
                r = rng.random()
                if r < 0.3:
                    verb = "MOVA"
                    args = tuple(P.q_to_wire(rng.uniform(kin.q_min * 0.05, kin.q_max * 0.05))) + (4_000_000,)
                elif r < 0.5:
                    verb, args = "VEL", tuple(P.q_to_wire(rng.uniform(-0.5, 0.5, 5) * kin.v_max)) + (20,)
                else:
                    verb, args = ["STOP", "POS?", "STAT?", "PING"][i % 4], ()
                try:
                    robot.request(verb, *args)
                    outcome[robot.client.last_request_seq] = "ok"
                except RobotError as exc:
                    outcome[robot.client.last_request_seq] = exc.code
        finally:
            stats = dict(robot.client.stats) if robot.client is not None else {}
            robot.close()
        executed = dev.executed_log()[n_before:]
    counts = {}
    for _, seq, verb, args in executed:
        assert sent.get(seq) == (verb, args), "executed something that was not sent"
        counts[seq] = counts.get(seq, 0) + 1
    pings = {s for s, (verb, _) in sent.items() if verb == "PING"}  # idempotent, never from the reply cache
    assert all(c == 1 for s, c in counts.items() if s not in pings)
    assert all(counts.get(s, 0) >= 1 if s in pings else counts.get(s, 0) == 1 for s, o in outcome.items() if o == "ok")
    assert dev.limit_violations == 0
    assert sim.server.channel.dropped > 5 and sim.server.channel.corrupted > 5
    assert stats["retries"] > 10 and stats["stale"] > 0  # late replies were discarded by SEQ
