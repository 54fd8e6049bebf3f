"""The rig runtime against the simulated robot over a pty: nothing moves before the operator's
enable; then the drives go on, the homing and the start pose run through the safety layer (at
its guarded speed), a disable stops them; fault injection on each motion path (start pose,
homing, docking) ends in a commanded stop with the drives off."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from colibri_dock.robot.faults import FaultConfig
from colibri_dock.robot.sim_server import start_sim_robot

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs POSIX ptys")

MOTION = ("HOME", "MOVA", "VEL")
Q_POWER_ON = np.array([1.0, 0.0, 0.0, 0.0, 0.0])  # not homed, away from home


class TerminalOperator:
    """An operator at a terminal: SPACE (``enabled``) and q (``quit``) set by the test."""

    tty = True

    def __init__(self) -> None:
        self.enabled = False
        self.quit = False

    def start(self) -> None:
        pass

    def close(self) -> None:
        pass


def make_runtime(url, tmp_path, operator, q_start=None, home=True, max_time_s=8.0):
    from colibri_core.kinematics import Kinematics
    from colibri_dock.config import DockConfig
    from colibri_dock.logging_jsonl import JsonlLogger
    from colibri_dock.perception.oracle import OraclePerception
    from colibri_dock.planning import StagedPlanner
    from colibri_dock.planning.limits import PlannerLimits
    from colibri_dock.robot.serial_robot import SerialRobot
    from colibri_dock.runtime import BringUp, RigOptions, RigRuntime
    from colibri_dock.safety import SafetyLayer
    from colibri_dock.sim.scene import SimScene
    from colibri_dock.sim.trial import load_sim_setup
    from colibri_dock.sim.world import sample_trial
    from colibri_dock.stack import DockStack

    cfg = DockConfig()
    camera, geometry, robot_cfg, T = load_sim_setup(cfg)
    kin = Kinematics(robot_cfg)
    spec = sample_trial(cfg.sim, kin, camera, geometry, T, seed=3, index=1)
    robot = SerialRobot(url, config=robot_cfg)
    robot.connect()
    safety = SafetyLayer(robot, cfg.safety, robot.clock)
    limits = PlannerLimits.from_safety(safety, kin, 0.07, cfg.planner)
    planner = StagedPlanner(cfg, kin, camera, T, geometry.trocar, limits)
    runtime = RigRuntime(cfg, DockStack(robot, safety, planner, OraclePerception(camera, geometry.trocar)),
                         RigOptions(scene=SimScene(spec, kin, t0=robot.clock.now()),
                                    logger=JsonlLogger(tmp_path / "run.jsonl"), operator=operator,
                                    max_time_s=max_time_s,
                                    bring_up=BringUp(home=home, q_start=spec.q_start if q_start is None else q_start)))
    return runtime, robot, spec


def in_background(runtime):
    th = threading.Thread(target=runtime.run, daemon=True)
    th.start()
    return th


def wait_for(cond, timeout_s=30.0):
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, "timed out"
        time.sleep(0.02)


def verbs(dev):
    return [(e[2], e[3]) for e in dev.executed_log()]


def test_nothing_moves_before_the_enable_then_bring_up_through_the_safety_layer(tmp_path):
    with start_sim_robot("pty", initial_q=Q_POWER_ON) as sim:
        dev, op = sim.device, TerminalOperator()
        runtime, robot, spec = make_runtime(sim.url, tmp_path, op, max_time_s=30.0)
        th = in_background(runtime)
        time.sleep(1.5)  # the operator has not pressed SPACE
        assert not any(v in MOTION or (v, a) == ("ENA", (1,)) for v, a in verbs(dev))
        assert not dev.enabled and np.allclose(dev.actual_q(), Q_POWER_ON) and runtime.cycles == 0
        op.enabled = True  # SPACE
        wait_for(lambda: runtime.ready)
        seq = [v for v, a in verbs(dev) if v in MOTION or v == "ENA"]
        assert seq[:3] == ["ENA", "HOME", "MOVA"]  # drives on, homing, start pose: in that order
        mova = next(a for v, a in verbs(dev) if v == "MOVA")
        assert mova[5] == 2_000_000  # VMAX: the safety layer's guarded speed (2 mm/s), not the full speed
        assert np.allclose(dev.actual_q(), spec.q_start, atol=1e-3)
        op.quit = True
        th.join(timeout=20)
        assert runtime.outcome == "stopped" and runtime.drives.confirmed
        assert not dev.enabled and not dev.watchdog
        robot.close()


def test_a_disable_stops_the_bring_up_and_the_run_waits_again(tmp_path):
    with start_sim_robot("pty") as sim:
        dev, op = sim.device, TerminalOperator()
        runtime, robot, spec = make_runtime(sim.url, tmp_path, op, max_time_s=30.0)
        th = in_background(runtime)
        op.enabled = True
        wait_for(lambda: any(v == "MOVA" for v, _ in verbs(dev)) and dev.moving())
        time.sleep(0.3)
        op.enabled = False  # SPACE again mid-move
        wait_for(lambda: not dev.moving(), 5.0)
        assert "STOP" in [v for v, _ in verbs(dev)] and not np.allclose(dev.actual_q(), spec.q_start, atol=1e-2)
        assert not runtime.ready and not dev.fault_reason  # a stop, not a fault: it waits for the next enable
        n_movas = sum(v == "MOVA" for v, _ in verbs(dev))
        time.sleep(0.5)
        assert sum(v == "MOVA" for v, _ in verbs(dev)) == n_movas  # nothing moves while disabled
        op.quit = True
        th.join(timeout=20)
        assert runtime.outcome == "stopped" and runtime.reason == "operator quit" and runtime.drives.confirmed
        assert not dev.enabled
        robot.close()


def test_fault_injection_start_pose_outside_the_soft_limits(tmp_path):
    with start_sim_robot("pty") as sim:
        dev = sim.device
        bad = np.array([14.8, 0.0, 2.0, 0.0, 0.0])  # inside the travel (15), outside the soft limits (14.5)
        runtime, robot, _ = make_runtime(sim.url, tmp_path, TerminalOperator(), q_start=bad)
        runtime.operator.enabled = True
        assert runtime.run() == "aborted" and "workspace" in runtime.reason
        assert not any(v == "MOVA" for v, _ in verbs(dev)) and runtime.drives.confirmed and not dev.enabled
        robot.close()


def test_fault_injection_homing_stall(tmp_path):
    with start_sim_robot("pty", initial_q=Q_POWER_ON, faults=FaultConfig(stall_axis="x", stall_after_s=0.0)) as sim:
        dev = sim.device
        runtime, robot, _ = make_runtime(sim.url, tmp_path, TerminalOperator())
        runtime.operator.enabled = True
        assert runtime.run() == "aborted" and "homing failed: STALL_X" in runtime.reason
        assert runtime.drives.confirmed and not dev.enabled and not dev.moving()
        assert not any(v == "MOVA" for v, _ in verbs(dev))
        robot.close()


def test_fault_injection_docking_fault_ends_in_a_stop_with_the_drives_off(tmp_path):
    from colibri_dock.cli import app

    with start_sim_robot("pty", faults=FaultConfig(fault_at_s=6.0)) as sim:  # mid-docking
        res = CliRunner().invoke(app, ["run", "--port", sim.url, "--camera", "sim:3:1", "--perception", "oracle",
                                       "--assume-enabled", "--home", "--log", str(tmp_path / "f.jsonl"),
                                       "--max-time", "30"])
        # the fault is seen by the state poll (robot_fault) or, when the machine is busy, first by the
        # velocity command it refuses (exception): either way a safety abort with the drives off
        assert res.exit_code == 1 and "aborted: safety violation:" in res.output, res.output
        assert ("robot_fault" in res.output or "FAULT: fault latched" in res.output), res.output
        assert "INJECTED" in res.output and "drives: stopped and disabled" in res.output
        assert not sim.device.enabled and not sim.device.moving()
