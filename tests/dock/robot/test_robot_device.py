"""The simulated controller (protocol 1.0 semantics) and the in-process SimRobot, on simulated time."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from colibri_core.kinematics import Kinematics
from colibri_dock.clock import SimClock
from colibri_dock.robot import protocol as P  # noqa: N812
from colibri_dock.robot.base import RobotError
from colibri_dock.robot.client import ProtocolClient
from colibri_dock.robot.device_model import DeviceModel
from colibri_dock.robot.faults import FaultConfig
from colibri_dock.robot.sim_robot import SimRobot


def send(dev, seq, verb, *args):
    return P.parse_reply(dev.handle_line(P.encode_request(seq, verb, args).rstrip(b"\n")))


def ready_device(clock=None, wdg_ms=None, **faults):
    clock = clock or SimClock()
    dev = DeviceModel(clock=clock, faults=FaultConfig(**faults))
    if wdg_ms is not None:
        assert send(dev, 0, "WDG", wdg_ms).ok
    assert send(dev, 1, "ENA", 1).ok and send(dev, 2, "HOME").ok
    for k in range(10):  # homing in place: the 0.2 s index search
        clock.advance(0.03)
        assert send(dev, 100 + k, "PING").ok  # feeds the watchdog (WDG 50 ms at power-on)
    assert send(dev, 4, "STAT?").values[0] == str(0b11)  # enabled + homed, at rest
    return dev, clock


def test_retried_mova_executes_once():
    dev, clock = ready_device()
    frame = P.encode_request(10, "MOVA", [1_000_000, 0, 0, 0, 0, 0]).rstrip(b"\n")
    r1 = dev.handle_line(frame)
    clock.advance(0.01)
    r2 = dev.handle_line(frame)  # the retry: same SEQ, same bytes
    assert r1 == r2 and P.parse_reply(r1).ok
    assert [e[2] for e in dev.executed].count("MOVA") == 1 and dev.cache_hits == 1
    # a different command with a new SEQ executes (and is BUSY: the first move still runs)
    assert send(dev, 11, "MOVA", 2_000_000, 0, 0, 0, 0, 0).code == P.E_BUSY


def test_a_heartbeat_between_a_request_and_its_retry_does_not_execute_it_twice():
    dev, clock = ready_device()
    frame = P.encode_request(10, "MOVA", [1_000_000, 0, 0, 0, 0, 0]).rstrip(b"\n")
    r1 = dev.handle_line(frame)
    assert send(dev, 10 + P.SEQ_MOD // 2, "PING").ok  # the link process's heartbeat, half the SEQ ring away
    clock.advance(0.01)
    assert dev.handle_line(frame) == r1  # the retry: answered from the reply cache
    assert [e[2] for e in dev.executed].count("MOVA") == 1 and dev.cache_hits == 1


class DropFirstReply:
    """A link to a DeviceModel that loses the first reply to a given verb."""

    def __init__(self, dev, verb):
        self.dev, self.verb, self.dropped, self.rx = dev, verb, False, []

    def write(self, data):
        reply = self.dev.handle_line(data.rstrip(b"\n"))
        if reply and not self.dropped and f" {self.verb} ".encode() in data:
            self.dropped = True
            return
        if reply:
            self.rx.append(reply.rstrip(b"\n"))

    def read_line(self, deadline):
        if self.rx:
            return self.rx.pop(0)
        self.dev.clock.sleep(max(0.0, deadline - self.dev.clock.now()))
        return None

    def close(self):
        pass


def test_driver_retry_after_a_lost_reply_executes_once():
    dev, clock = ready_device()
    link = DropFirstReply(dev, "MOVA")
    client = ProtocolClient(link, clock, timeout_s=0.05, retries=2)
    client.request("MOVA", 1_000_000, 0, 0, 0, 0, 0)
    assert link.dropped and client.stats["retries"] == 1
    assert [e[2] for e in dev.executed].count("MOVA") == 1


def test_watchdog_fires_when_the_host_goes_quiet():
    clock = SimClock()
    robot = SimRobot(clock=clock, heartbeat_s=None)
    robot.bring_up()
    robot.velocity(np.array([1.0, 0, 0, 0, 0]), 0.1)
    clock.advance(0.04)
    assert not robot.state().watchdog  # quiet for 40 ms < the power-on WDG of 50 ms
    clock.advance(0.1)  # quiet for 100 ms
    st = robot.state()
    assert st.watchdog and st.fault and st.fault_reason == "WATCHDOG" and not st.moving
    assert not st.enabled  # the drives went off once the controlled stop ended
    with pytest.raises(RobotError) as exc:
        robot.move_to(np.zeros(5))
    assert exc.value.code == P.E_FAULT
    assert robot.device.watchdog_fires == 1
    assert robot.device.max_enabled_gap_s == pytest.approx(0.05, abs=0.005)  # until the watchdog fired
    # a watchdog stop was a controlled stop under power: CLR keeps the homing (an e-stop does not)
    robot.clear()
    st = robot.state()
    assert st.homed and not st.enabled and not st.fault
    robot.enable(True)
    robot.move_to(np.array([0.2, 0, 0, 0, 0]))
    assert robot.wait_idle().q[0] == pytest.approx(0.2)


def test_heartbeat_keeps_the_watchdog_fed_while_the_planner_waits():
    clock = SimClock()
    robot = SimRobot(clock=clock)  # heartbeat_s=0.01 emulated
    robot.bring_up()
    clock.advance(5.0)
    assert not robot.state().fault
    assert robot.link.heartbeats >= 90


def test_watchdog_period_is_settable_within_range():
    dev, clock = ready_device()
    assert send(dev, 5, "WDG", 500).ok and send(dev, 6, "WDG?").values == ("500",)
    assert send(dev, 7, "WDG", 5).code == P.E_BADARG
    clock.advance(0.4)
    assert not dev.watchdog
    clock.advance(0.2)
    dev.advance()
    assert dev.watchdog


def test_estop_latches_until_clr_and_home():
    dev, clock = ready_device(wdg_ms=5000)
    assert send(dev, 10, "VEL", 1_000_000, 0, 0, 0, 0, 50).ok
    clock.advance(0.02)
    assert send(dev, 11, "ESTOP").ok
    bits = int(send(dev, 12, "STAT?").values[0])
    assert bits & (1 << P.BIT_ESTOP) and bits & (1 << P.BIT_FAULT) and not bits & (1 << P.BIT_ENABLED)
    assert not dev.moving()
    assert send(dev, 13, "ENA", 1).code == P.E_FAULT
    assert send(dev, 14, "HOME").code == P.E_FAULT
    assert send(dev, 15, "CLR").ok
    assert send(dev, 16, "MOVA", 0, 0, 0, 0, 0, 0).code == P.E_NOTENA
    assert send(dev, 17, "ENA", 1).ok
    assert send(dev, 18, "MOVA", 0, 0, 0, 0, 0, 0).code == P.E_NOTHOMED
    assert send(dev, 19, "HOME").ok
    clock.advance(0.5)
    assert send(dev, 20, "MOVA", 100_000, 0, 0, 0, 0, 0).ok


def test_error_codes():
    clock = SimClock()
    dev = DeviceModel(clock=clock)
    assert send(dev, 1, "MOVA", 0, 0, 0, 0, 0, 0).code == P.E_NOTENA
    assert send(dev, 2, "HOME").code == P.E_NOTENA
    assert send(dev, 3, "ENA", 2).code == P.E_BADARG
    assert send(dev, 4, "XYZ").code == P.E_UNKNOWN
    dev, clock = ready_device()
    assert send(dev, 10, "MOVA", 16_000_000, 0, 0, 0, 0, 0).code == P.E_LIMIT
    assert send(dev, 11, "MOVA", 0, 0, 0, 0, 0, -5).code == P.E_BADARG
    assert send(dev, 12, "VEL", 0, 0, 0, 0, 0, 101).code == P.E_BADARG  # TTL > 100 ms
    assert send(dev, 13, "VEL", 0, 0, 0, 0, 0, 0).code == P.E_BADARG
    assert send(dev, 14, "VEL", 5_000_000, 0, 0, 0, 0, 50).code == P.E_LIMIT  # above 4 mm/s
    assert send(dev, 15, "MOVA", 5_000_000, 0, 0, 0, 0, 0).ok
    assert send(dev, 16, "HOME").code == P.E_BUSY
    assert send(dev, 17, "VEL", 0, 0, 0, 0, 0, 50).code == P.E_BUSY


def test_velocity_towards_a_travel_limit_is_rejected_before_it_is_reached():
    dev, clock = ready_device(clock=SimClock())
    dev.p[0] = 14.95
    assert send(dev, 10, "VEL", 1_000_000, 0, 0, 0, 0, 100).code == P.E_LIMIT
    assert send(dev, 11, "VEL", 100_000, 0, 0, 0, 0, 100).ok  # 0.01 mm + braking: fits
    clock.advance(1.0)
    dev.advance()
    assert dev.p[0] <= 15.0 and dev.limit_violations == 0


def test_move_timing_matches_the_time_optimal_profile_and_positions_are_quantised():
    clock = SimClock()
    robot = SimRobot(clock=clock)
    robot.bring_up()
    kin = Kinematics()
    target = np.array([3.0, -1.0, 2.0, 0.05, -0.02])
    t0 = clock.now()
    robot.move_to(target)
    expected = robot.device.move_duration(np.zeros(5), target)
    assert expected == pytest.approx(kin.min_time(np.zeros(5), target), rel=0.05)
    clock.advance(expected * 0.5)
    st = robot.state()
    assert st.moving and 0 < st.q[0] < 3.0
    clock.advance(expected * 0.5 + 1e-6)
    assert robot.state().moving  # settling
    clock.advance(robot.config.settling_time_s)
    st = robot.state()
    assert not st.moving and np.allclose(st.q, target, atol=1e-5)
    assert clock.now() - t0 == pytest.approx(expected + robot.config.settling_time_s, abs=1e-5)
    res = kin.resolution
    assert np.allclose(np.round(st.q / res) * res, st.q, atol=1e-12)
    # a slower move (v_max 1 mm/s on the translations) takes longer
    robot.move_to(np.zeros(5), v_max=1.0)
    assert robot.device.move_duration(target, np.zeros(5), frac=0.25) > expected


def test_velocity_ttl_expiry_brings_the_robot_to_rest():
    clock = SimClock()
    robot = SimRobot(clock=clock)
    robot.bring_up()
    robot.velocity(np.array([0, 2.0, 0, 0, 0]), 0.1)
    clock.advance(0.3)
    q = robot.true_q()
    # ramp 0 -> 2 mm/s in 0.05 s, hold 0.05 s, ramp down 0.05 s: 0.05 + 0.1 + 0.05 mm
    assert q[1] == pytest.approx(0.2, abs=1e-6)
    assert not robot.state().moving


def test_stop_decelerates_a_move():
    clock = SimClock()
    robot = SimRobot(clock=clock)
    robot.bring_up()
    robot.move_to(np.array([10.0, 0, 0, 0, 0]))
    clock.advance(1.0)
    robot.stop()
    q_at_stop = robot.true_q()[0]
    clock.advance(0.5)
    q = robot.true_q()[0]
    assert q_at_stop < q <= q_at_stop + 4.0 ** 2 / (2 * 40.0) + 1e-9
    assert not robot.state().moving


def test_injected_stall_limit_and_fault():
    dev, clock = ready_device(wdg_ms=5000, stall_axis="y")
    assert send(dev, 10, "MOVA", 0, 1_000_000, 0, 0, 0, 0).ok
    clock.advance(0.5)
    dev.advance()
    assert dev.fault_reason == "STALL_Y" and dev.actual_q()[1] == 0.0
    dev, clock = ready_device(wdg_ms=5000, limit_axis="z", limit_at_s=1.0)
    clock.advance(1.0)
    vals = send(dev, 10, "STAT?").values
    assert int(vals[0]) & (1 << (P.BIT_LIMIT0 + 2)) and vals[1] == "LIMIT_Z"
    dev, clock = ready_device(wdg_ms=5000, fault_at_s=2.0)
    clock.advance(2.0)
    assert send(dev, 10, "MOVA", 0, 0, 0, 0, 0, 0).code == P.E_FAULT


def test_link_loss_faults_the_robot_and_the_device_watchdog_stops_it():
    clock = SimClock()
    robot = SimRobot(clock=clock, faults=FaultConfig(link_down_after_s=3.0))
    robot.bring_up()
    robot.velocity(np.array([0.5, 0, 0, 0, 0]), 0.1)
    clock.advance(3.0)
    with pytest.raises(RobotError) as exc:
        robot.velocity(np.array([0.5, 0, 0, 0, 0]), 0.1)
    assert exc.value.code == "LINK"
    st = robot.state()
    assert st.fault and st.fault_reason.startswith("LINK") and not st.ok_to_move
    with pytest.raises(RobotError) as exc:
        robot.move_to(np.zeros(5))
    assert exc.value.code == "LINK"
    clock.advance(0.5)
    robot.device.advance()
    assert robot.device.watchdog and not robot.device.moving()


def recover(robot, clock, tries: int = 20) -> None:
    """CLR + bring-up over the lossy link, retried (each step may fail on lost frames)."""
    for _ in range(tries):
        clock.advance(0.2)  # CLR is BUSY until the controlled stop ended
        try:
            robot.request("CLR")
            robot.bring_up()
            return
        except RobotError:
            continue
    raise AssertionError("no recovery")


def test_fault_injection_10000_frames_in_process():
    """Drops, corruption and delays (some beyond the 50 ms timeout): nothing executes that was not
    sent, nothing executes twice, every acknowledged command executed exactly once, every other
    outcome reached the caller as a RobotError, and no limit was ever violated."""
    clock = SimClock()
    faults = FaultConfig(drop_p=0.05, corrupt_p=0.05, delay_ms=60.0, seed=3)
    robot = SimRobot(clock=clock, faults=faults, link_loss_after=10_000)
    robot.connect()
    n_before = robot.device.executed_count
    sent: dict[int, tuple] = {}  # every frame the host sent: seq -> (verb, args)
    outcome: dict[int, str] = {}
    orig_request, orig_seq = robot.client.request, robot.link.seq_source

    def recording_request(verb, *args, **kw):
        try:
            return orig_request(verb, *args, **kw)
        finally:
            sent[robot.client.last_request_seq] = (verb, tuple(int(a) for a in args))

    def recording_heartbeat_seq():
        seq = orig_seq()
        sent[seq] = ("PING", ())
        return seq

    robot.client.request = recording_request
    robot.link.seq_source = recording_heartbeat_seq
    robot.bring_up()
    rng = np.random.default_rng(0)
    kin = robot.kinematics
    n_err = n_recovered = 0
    for i in range(6000):
        r = rng.random()
        if r < 0.3:
            q = rng.uniform(kin.q_min * 1.1, kin.q_max * 1.1)  # some outside the travel: ERR LIMIT
            verb, args = "MOVA", tuple(P.q_to_wire(q)) + (int(rng.integers(0, 4_000_000)),)
        elif r < 0.6:
            qdot = rng.uniform(-1, 1, 5) * kin.v_max * 1.05
            verb, args = "VEL", tuple(P.q_to_wire(qdot)) + (int(rng.integers(1, 101)),)
        else:
            verb, args = ["STOP", "POS?", "STAT?", "PING", "LIM?"][i % 5], ()
        try:
            robot.request(verb, *args)
            outcome_i = "ok"
        except RobotError as exc:
            outcome_i = exc.code
            n_err += 1
        outcome[robot.client.last_request_seq] = outcome_i
        clock.advance(float(rng.uniform(0, 0.03)))
        if robot.device.fault_reason is not None:  # a watchdog after several frames lost in a row
            recover(robot, clock)
            n_recovered += 1
    dev = robot.device
    frames = robot.client.stats["attempts"] + robot.link.heartbeats + dev.frames_valid  # requests + replies
    assert frames >= 10_000
    assert robot.channel.dropped > 200 and robot.channel.corrupted > 200 and robot.client.stats["stale"] > 50
    counts: dict[int, int] = {}
    for _, seq, verb, args in list(dev.executed)[n_before:]:
        assert sent.get(seq) == (verb, args), "executed something other than what was sent"
        if verb != "PING":  # idempotent and never answered from the reply cache (docs/protocol.md 6)
            counts[seq] = counts.get(seq, 0) + 1
    assert all(c == 1 for c in counts.values()), "a command executed twice"
    pinged = {seq for _, seq, verb, _ in list(dev.executed)[n_before:] if verb == "PING"}
    for seq, out in outcome.items():
        if sent[seq][0] == "PING":
            assert out != "ok" or seq in pinged
        elif out == "ok":
            assert counts.get(seq, 0) == 1
        else:
            assert counts.get(seq, 0) <= 1
    assert dev.limit_violations == 0
    assert n_err > 0 and robot.client.stats["timeouts"] > 0
    assert n_recovered < 60  # a watchdog trip needs ~3 lost frames in a row (31 with this seed)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=120), max_size=8))
def test_device_never_executes_garbage(lines):
    clock = SimClock()
    dev = DeviceModel(clock=clock)
    for line in lines:
        reply = dev.handle_line(line)
        clock.advance(0.01)
        assert reply is None or P.parse_reply(reply) is not None
    assert dev.executed_count == 0  # random bytes never pass the CRC and framing


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(sorted(P.VERBS)), st.lists(st.floats(-1.2, 1.2), min_size=5, max_size=5),
                          st.integers(-5, 4_500_000), st.floats(0.0, 0.3)), max_size=25))
def test_device_survives_any_valid_command_sequence_within_limits(cmds):
    clock = SimClock()
    dev, clock = ready_device(clock=clock, wdg_ms=5000)
    kin = dev.kin
    for seq, (verb, unit, last, dt) in enumerate(cmds, start=100):
        if verb == "MOVA":
            args = P.q_to_wire(np.array(unit) * kin.q_max) + [last]
        elif verb == "VEL":
            args = P.q_to_wire(np.array(unit) * kin.v_max) + [last % 130]
        else:
            args = [int(last % 7000)][: P.VERBS[verb]] if verb != "ENA" else [last % 3]
        reply = P.parse_reply(dev.handle_line(P.encode_request(seq, verb, args).rstrip(b"\n")))
        assert reply is not None and reply.seq == seq and (reply.ok or reply.code in P.ERROR_CODES)
        clock.advance(dt)
        dev.advance()
        q = dev.actual_q()
        assert np.all(q >= kin.q_min - 1e-9) and np.all(q <= kin.q_max + 1e-9)
    assert dev.limit_violations == 0
