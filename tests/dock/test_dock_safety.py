"""Each safety check fires, and the firing ends in a commanded stop on the (simulated) robot."""

import numpy as np
import pytest

from colibri_core.config import config_from_dict
from colibri_dock.clock import SimClock
from colibri_dock.robot.faults import FaultConfig
from colibri_dock.robot.sim_robot import SimRobot
from colibri_dock.safety import SafetyConfig, SafetyLayer, SafetyViolation

Q0 = np.array([0.0, 0.0, 2.0, 0.0, 0.0])


def make(q_start=Q0, faults=None, **cfg):
    clock = SimClock()
    robot = SimRobot(clock=clock, faults=faults)
    robot.bring_up(q_start)
    layer = SafetyLayer(robot, SafetyConfig(**cfg), clock)
    return robot, layer, clock


def executed_verbs(robot, since):
    """Verbs the robot executed since ``since`` (heartbeat PINGs left out)."""
    return [e[2] for e in list(robot.device.executed)[since:] if e[2] != "PING"]


def fire(robot, layer, check, fn):
    """Run fn, expect SafetyViolation(check), and return the verbs the robot executed meanwhile."""
    n = robot.device.executed_count
    n_events = len(layer.violations)
    with pytest.raises(SafetyViolation) as exc:
        fn()
    assert exc.value.check == check, exc.value
    assert len(layer.violations) == n_events + 1 and layer.violations[-1].check == check
    verbs = executed_verbs(robot, n)
    assert "STOP" in verbs  # the commanded stop
    assert "VEL" not in verbs and "MOVA" not in verbs  # the offending command never reached the robot
    return verbs


def test_empty_section_gives_defaults():
    cfg = config_from_dict({}, SafetyConfig, source="safety")
    assert cfg.max_ttl_s == 0.1 and cfg.rate_policy == "stop"


def test_normal_velocity_stream_passes_and_moves():
    robot, layer, clock = make()
    for _ in range(30):
        layer.velocity(np.array([0.5, 0, 0, 0, 0]), 0.05, perception_time=clock.now())
        clock.advance(0.033)
    assert layer.events == []
    assert robot.true_q()[0] > 0.4


def test_nonfinite_fires():
    robot, layer, _ = make()
    fire(robot, layer, "nonfinite", lambda: layer.velocity(np.array([np.nan, 0, 0, 0, 0]), 0.05))


@pytest.mark.parametrize("ttl", [0.0, -0.01, 0.2])
def test_ttl_fires(ttl):
    robot, layer, _ = make()
    fire(robot, layer, "ttl", lambda: layer.velocity(np.array([0.1, 0, 0, 0, 0]), ttl))


def test_velocity_cap_fires_and_clamp_policy_scales():
    robot, layer, _ = make()
    fire(robot, layer, "velocity", lambda: layer.velocity(np.array([0.0, 4.5, 0, 0, 0]), 0.05))
    robot2, layer2, clock2 = make(rate_policy="clamp", max_acceleration_mm_s2=10000.0, max_step_mm=5.0)
    out = layer2.velocity(np.array([0.0, 8.0, 0, 0, 0]), 0.05)
    assert out[1] == pytest.approx(4.0)  # the tightest cap (joint speed: 2x) wins over the tip speed (1.6x)
    assert layer2.counts() == {"clamp:velocity": 1, "clamp:tip_speed": 1} and layer2.violations == []
    assert robot2.device.executed[-1][2] == "VEL" and robot2.device.executed[-1][3][1] == 4_000_000


def test_tip_speed_fires():
    # a tilt of 0.3 rad/s with the tip 20 mm from the tilt centre: 6 mm/s at the tip
    robot, layer, _ = make(q_start=np.array([0, 0, 20.0, 0, 0]), max_acceleration_rad_s2=100.0)
    fire(robot, layer, "tip_speed", lambda: layer.velocity(np.array([0, 0, 0, 0.3, 0]), 0.05))


def test_step_fires():
    robot, layer, _ = make(max_acceleration_mm_s2=10000.0)
    fire(robot, layer, "step", lambda: layer.velocity(np.array([3.5, 0, 0, 0, 0]), 0.1))


def test_acceleration_fires_on_a_jump_but_not_on_a_ramp():
    robot, layer, clock = make()
    for v in (0.6, 1.2, 1.8):  # 0.6 mm/s per 33 ms = 18 mm/s^2 < 40
        layer.velocity(np.array([v, 0, 0, 0, 0]), 0.05)
        clock.advance(0.033)
    fire(robot, layer, "acceleration", lambda: layer.velocity(np.array([-1.8, 0, 0, 0, 0]), 0.05))


def test_workspace_fires_on_move_target_and_commanded_velocity():
    robot, layer, clock = make()
    # inside the robot's travel (15 mm) but outside the soft limit (15 - 0.5)
    fire(robot, layer, "workspace", lambda: layer.move_to(np.array([14.8, 0, 2, 0, 0])))
    robot, layer, clock = make(q_start=np.array([14.45, 0, 2, 0, 0]))
    fire(robot, layer, "workspace", lambda: layer.velocity(np.array([0.8, 0, 0, 0, 0]), 0.1))


def test_predicted_workspace_fires_on_braking_distance():
    robot, layer, clock = make(q_start=np.array([14.2, 0, 2, 0, 0]), max_acceleration_mm_s2=1e4)
    # commanded q + qdot ttl = 14.47 (inside 14.5) but the rest point after braking is 14.58
    fire(robot, layer, "predicted_workspace", lambda: layer.velocity(np.array([3.0, 0, 0, 0, 0]), 0.09))


def test_axis_outside_soft_limits_may_only_move_back():
    robot, layer, clock = make(q_start=np.array([14.8, 0, 2, 0, 0]))
    layer.velocity(np.array([-0.5, 0, 0, 0, 0]), 0.05)  # towards the inside: allowed
    fire(robot, layer, "workspace", lambda: layer.move_to(np.array([14.9, 0, 2, 0, 0])))


def test_insertion_depth_fires_for_moves_and_velocities():
    robot, layer, clock = make()
    layer.set_insertion_reference(robot.pose())
    layer.move_to(Q0 + [0, 0, 3.0, 0, 0])  # 3 mm deep: fine
    robot.wait_idle()
    assert layer.insertion(robot.pose())[0] == pytest.approx(3.0, abs=1e-4)
    fire(robot, layer, "insertion_depth", lambda: layer.move_to(Q0 + [0, 0, 9.0, 0, 0]))
    robot, layer, clock = make(max_insertion_depth_mm=0.05)
    layer.set_insertion_reference(robot.pose())
    fire(robot, layer, "insertion_depth", lambda: layer.velocity(np.array([0, 0, 0.7, 0, 0]), 0.1))


def test_insertion_reference_from_entry_point_and_direction():
    robot, layer, clock = make()
    tip = robot.tool_pose()[:3, 3]
    layer.set_insertion_reference(entry_point=tip + [0, 0, 1.0], direction=[0, 0, 2.0])
    assert layer.insertion(robot.pose())[0] == pytest.approx(-1.0, abs=1e-4)
    fire(robot, layer, "insertion_depth", lambda: layer.move_to(Q0 + [0, 0, 9.5, 0, 0]))


def test_insertion_lateral_and_tilt_fire_once_inside():
    robot, layer, clock = make()
    layer.set_insertion_reference(robot.pose())
    fire(robot, layer, "insertion_lateral", lambda: layer.move_to(Q0 + [0.5, 0, 1.0, 0, 0]))
    robot, layer, clock = make(q_start=np.zeros(5))
    layer.set_insertion_reference(robot.pose())
    fire(robot, layer, "insertion_tilt", lambda: layer.move_to(np.array([0, 0, 0.5, 0.1, 0])))
    # the same lateral offset before the entry plane (approach) is allowed
    robot, layer, clock = make()
    layer.set_insertion_reference(robot.pose())
    layer.move_to(Q0 + [0.5, 0, -1.0, 0, 0])


def test_stale_perception_commands_a_stop_not_the_velocity():
    robot, layer, clock = make()
    layer.velocity(np.array([0.6, 0, 0, 0, 0]), 0.1, perception_time=clock.now())
    clock.advance(0.05)
    n = robot.device.executed_count
    out = layer.velocity(np.array([1.2, 0, 0, 0, 0]), 0.1, perception_time=clock.now() - 0.4)
    assert np.all(out == 0)
    assert executed_verbs(robot, n) == ["STOP"]
    assert layer.counts() == {"stale:stale_perception": 1} and layer.violations == []
    clock.advance(0.5)
    assert not robot.state().moving


def test_estop_latched_until_clear_and_home():
    robot, layer, clock = make()
    layer.velocity(np.array([0.5, 0, 0, 0, 0]), 0.05)
    layer.estop()
    assert robot.state().estop
    fire(robot, layer, "estop_latched", lambda: layer.velocity(np.array([0.1, 0, 0, 0, 0]), 0.05))
    with pytest.raises(SafetyViolation):
        layer.home()  # not before clear()
    layer.clear()
    fire(robot, layer, "estop_latched", lambda: layer.move_to(Q0))  # still latched: not homed yet
    layer.enable(True)
    layer.home()
    layer.velocity(np.array([0.1, 0, 0, 0, 0]), 0.05)  # released
    assert robot.device.executed[-1][2] == "VEL"


def test_fault_latched_after_a_violation_until_reset():
    robot, layer, clock = make()
    fire(robot, layer, "ttl", lambda: layer.velocity(np.zeros(5), 0.5))
    fire(robot, layer, "fault_latched", lambda: layer.velocity(np.zeros(5), 0.05))
    layer.reset()
    layer.velocity(np.array([0.1, 0, 0, 0, 0]), 0.05)
    assert robot.device.executed[-1][2] == "VEL"


def test_robot_fault_and_not_ready_fire():
    robot, layer, clock = make(faults=FaultConfig(fault_at_s=30.0))
    clock.advance(31.0)
    fire(robot, layer, "robot_fault", lambda: layer.velocity(np.array([0.1, 0, 0, 0, 0]), 0.05))
    clock = SimClock()
    robot = SimRobot(clock=clock)
    robot.enable(True)  # enabled, not homed
    layer = SafetyLayer(robot, SafetyConfig(), clock)
    fire(robot, layer, "not_ready", lambda: layer.move_to(np.zeros(5)))


def test_any_exception_becomes_stop_and_fault():
    # the robot rejects every VEL (ERR BUSY): RobotError inside -> stop + FAULT
    robot, layer, clock = make(faults=FaultConfig(fail_verbs=["VEL"]))
    with pytest.raises(SafetyViolation) as exc:
        layer.velocity(np.array([0.1, 0, 0, 0, 0]), 0.05)
    assert exc.value.check == "exception" and "BUSY" in exc.value.message
    assert robot.device.executed[-1][2] == "STOP" and layer.fault is not None

    class Broken:  # a robot whose state() raises
        kinematics = robot.kinematics
        stops = 0

        def state(self):
            raise ZeroDivisionError("boom")

        def stop(self):
            Broken.stops += 1

    layer2 = SafetyLayer(Broken(), SafetyConfig(), clock)
    with pytest.raises(SafetyViolation) as exc:
        layer2.move_to(np.zeros(5))
    assert exc.value.check == "exception" and Broken.stops == 1 and layer2.fault.startswith("exception")


def test_stall_fault_surfaces_as_robot_fault():
    robot, layer, clock = make(faults=FaultConfig(stall_axis="x", stall_after_s=0.0))
    layer.move_to(Q0 + [2.0, 0, 0, 0, 0])
    clock.advance(0.5)
    st = robot.state()
    assert st.fault and st.fault_reason == "STALL_X"
    fire(robot, layer, "robot_fault", lambda: layer.move_to(Q0))


def test_malformed_commands_become_violations_not_crashes():
    robot, layer, _ = make()
    fire(robot, layer, "ttl", lambda: layer.velocity(np.zeros(5), None))
    layer.reset()
    fire(robot, layer, "exception", lambda: layer.velocity("fast please", 0.05))
    layer.reset()
    fire(robot, layer, "exception", lambda: layer.move_to([1.0, 2.0]))  # wrong length
    assert all(isinstance(e.command, dict) for e in layer.events)


def test_guarded_move_reaches_the_target_at_the_guarded_speed_and_checks_first():
    robot, layer, clock = make(guarded_move_speed_mm_s=1.5)
    st = layer.guarded_move(Q0 + [1.0, 0, 0, 0.05, 0])
    assert np.allclose(st.q, Q0 + [1.0, 0, 0, 0.05, 0], atol=1e-4) and not st.moving
    mova = [e for e in robot.device.executed if e[2] == "MOVA"][-1]
    assert mova[3][5] == 1_500_000  # VMAX nm/s
    fire(robot, layer, "workspace", lambda: layer.guarded_move(Q0 + [14.6, 0, 0, 0, 0]))
    layer.reset()
    fire(robot, layer, "velocity", lambda: layer.guarded_move(Q0 + [1.0, 0, 0, 0, 0], v_max=6.0))
    layer.reset()
    fire(robot, layer, "nonfinite", lambda: layer.guarded_move(Q0 + [np.nan, 0, 0, 0, 0]))


def test_guarded_move_stops_on_request_and_on_a_fault():
    from colibri_dock.safety import MotionStopped

    robot, layer, clock = make()
    n = robot.device.executed_count
    with pytest.raises(MotionStopped):
        layer.guarded_move(Q0 + [3.0, 0, 0, 0, 0], should_stop=lambda: clock.now() > 0.5 + robot.device.t0)
    assert "STOP" in executed_verbs(robot, n) and layer.fault is None  # a stop, nothing latched
    clock.advance(0.5)
    assert not robot.state().moving and robot.state().q[0] < 2.5
    robot, layer, clock = make(faults=FaultConfig(stall_axis="y", stall_after_s=0.0))
    with pytest.raises(SafetyViolation) as exc:
        layer.guarded_move(Q0 + [0, 1.0, 0, 0, 0])
    assert exc.value.check == "robot_fault" and "STALL_Y" in str(exc.value)


def test_homing_is_checked_before_home():
    from colibri_core.schemas import AxisLimits

    clock = SimClock()
    robot = SimRobot(clock=clock, initial_q=np.array([2.0, 0, 0, 0, 0]))
    robot.enable(True)
    limits = AxisLimits(x_mm=(1.0, 10.0), y_mm=(-10.0, 10.0), z_mm=(-5.0, 20.0), a_rad=(-0.4, 0.4),
                        b_rad=(-0.4, 0.4))
    layer = SafetyLayer(robot, SafetyConfig(soft_limits=limits), clock)  # home (x 0) outside
    with pytest.raises(SafetyViolation) as exc:
        layer.home()
    assert exc.value.check == "workspace" and "homing target" in str(exc.value)
    assert "HOME" not in [e[2] for e in robot.device.executed]
    layer = SafetyLayer(robot, SafetyConfig(max_velocity_mm_s=1.5), clock)  # the device homes at 2 mm/s
    with pytest.raises(SafetyViolation) as exc:
        layer.home()
    assert exc.value.check == "velocity" and "HOME" not in [e[2] for e in robot.device.executed]
    layer = SafetyLayer(robot, SafetyConfig(), clock)
    layer.home()
    assert robot.state().homed


def test_executor_shapes_against_the_safety_layers_clock_so_a_preempted_host_is_no_false_stop():
    """The executor shapes each velocity to the acceleration cap, the safety layer checks it a
    moment later on the same clock. A host preempted between the two reads on one cycle (6 ms
    here) made the next cycle's time look shorter to the safety layer than to the executor: an
    'acceleration 1.10x the cap' stop under load. Shaped against the layer's own record, every
    command of a full-speed ramp passes."""
    from colibri_dock.loop import CommandExecutor
    from colibri_dock.planning import Command

    robot, layer, clock = make()
    executor = CommandExecutor(layer, ttl_s=0.07)
    checked = layer.velocity

    def preempted_once(*args, **kwargs):
        if not getattr(preempted_once, "done", False) and clock.now() > 0.03:
            preempted_once.done = True
            clock.advance(0.006)         # the host is preempted after the executor read the clock
        return checked(*args, **kwargs)

    layer.velocity = preempted_once
    for _ in range(12):                  # ask for full speed at once: the executor ramps at the cap
        executor.execute(Command("velocity", qdot=np.array([4.0, 0.0, 0.0, 0.0, 0.0])))
        clock.advance(1 / 30)
    assert layer.violations == [] and executor.shaped >= 3   # (the old executor: "acceleration 1.06x the cap")
    assert layer.velocity_in_effect()[0][0] > 3.0
