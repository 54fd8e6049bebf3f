"""The simulated controller ("firmware") of the 5-DoF robot, shared by ``SimRobot`` (in-process)
and the ``colibri-dock sim-robot`` process.

It speaks protocol 1.0 (:mod:`colibri_dock.robot.protocol`): one line in, at most one line out
(``None`` = dropped silently). Its state evolves lazily and exactly: every call integrates the
motion analytically up to ``clock.now()`` (trapezoidal profiles under the limits of
``configs/robot.yaml``), splitting at events (watchdog deadline, velocity TTL expiry, end of a
move, end of settling, injected faults), so a :class:`~colibri_dock.clock.SimClock` makes it run
as fast as the host calls it.

Motion model:
* ``MOVA``: a straight line in joint space, all axes start and arrive together; the path
  parameter follows a trapezoid whose speed and acceleration keep every axis within its own
  maximum (the translation axes at ``VMAX`` nm/s at most, the tilts at the same fraction of
  their maximum). Then ``settling_time_s`` during which the robot still reports ``moving``.
* ``VEL``: each axis ramps to its commanded speed at its maximum acceleration, holds it until
  the TTL expires, then ramps to zero (also the controlled stop of ``STOP``, the watchdog and
  faults). ``ESTOP`` and ``ENA 0`` halt at once (piezo motors stop when unpowered).
* Encoders quantise reported positions to ``encoder_resolution_nm`` / ``_urad``.
* Travel limits are enforced before a command is accepted (``ERR LIMIT``): the target of a
  move, and for ``VEL`` the point where the axis would come to rest after the TTL. A travel
  overrun anyway (a bug) clamps the axis, latches ``LIMIT_<AXIS>`` and counts in
  ``limit_violations``.
"""

from __future__ import annotations

import math
import random
import threading
from collections import deque

import numpy as np

from colibri_core.kinematics import AXES, Kinematics
from colibri_core.schemas import RobotConfig
from colibri_dock.clock import Clock, WallClock
from colibri_dock.robot import protocol as P  # noqa: N812
from colibri_dock.robot.faults import AXIS_INDEX, FaultConfig

FIRMWARE = "sim-1.0.0"
HOMING_SPEED_FRACTION = P.HOMING_SPEED_FRACTION
HOMING_INDEX_S = 0.2  # index-mark search at the end of homing
FOLLOWING_ERROR = np.array([0.02, 0.02, 0.02, 2e-4, 2e-4])  # mm, rad: stall detection threshold
WDG_DEFAULT_MS = 50  # power-on watchdog (dVRK: 30 ms); hosts set theirs with WDG on connect
WDG_RANGE_MS = (20, 5000)
_EPS_T = 1e-12


def _ramp(p: np.ndarray, v: np.ndarray, vt: np.ndarray, a: np.ndarray, dt: float):
    """Per axis: ramp velocity v -> vt at acceleration a, then hold; state after dt."""
    dv = vt - v
    tr = np.abs(dv) / a
    s = np.sign(dv)
    full = dt >= tr
    p_full = p + 0.5 * (v + vt) * tr + vt * (dt - tr)
    p_part = p + v * dt + 0.5 * s * a * dt * dt
    v_part = v + s * a * dt
    return np.where(full, p_full, p_part), np.where(full, vt, v_part)


class _PathProfile:
    """Trapezoid of a path parameter s: 0 -> 1 under speed vs and acceleration acc."""

    def __init__(self, vs: float, acc: float) -> None:
        if vs * vs / acc >= 1.0:  # triangle
            self.ta = math.sqrt(1.0 / acc)
            self.vp = acc * self.ta
            self.tc = 0.0
        else:
            self.ta = vs / acc
            self.vp = vs
            self.tc = (1.0 - vs * self.ta) / vs
        self.acc = acc
        self.T = 2 * self.ta + self.tc

    def at(self, tau: float) -> tuple[float, float]:
        a, ta, tc, T = self.acc, self.ta, self.tc, self.T
        if tau <= 0:
            return 0.0, 0.0
        if tau >= T:
            return 1.0, 0.0
        if tau < ta:
            return 0.5 * a * tau * tau, a * tau
        if tau < ta + tc:
            return 0.5 * a * ta * ta + self.vp * (tau - ta), self.vp
        r = T - tau
        return 1.0 - 0.5 * a * r * r, a * r


class DeviceModel:
    """The robot controller: protocol in, motion out. Thread-safe (one lock)."""

    def __init__(self, config: RobotConfig | None = None, clock: Clock | None = None,
                 faults: FaultConfig | None = None, initial_q: np.ndarray | None = None,
                 log_limit: int = 200_000) -> None:
        self.config = config or RobotConfig()
        self.kin = Kinematics(self.config)
        self.clock = clock or WallClock()
        self.faults = faults or FaultConfig()
        self.lock = threading.RLock()
        self.t = self.clock.now()
        self.t0 = self.t
        q0 = self.config.home_position if initial_q is None else initial_q
        self.p = np.asarray(q0, dtype=float).reshape(5).copy()
        if not np.all(self.kin.within_limits(self.p)):
            raise ValueError(f"initial position {self.p.tolist()} outside the travel limits")
        self.v = np.zeros(5)
        self.vt = np.zeros(5)
        self.t_exp = math.inf
        self.mode = "ramp"  # "ramp" (velocity / stop / rest), "move", "homing_move", "homing_index"
        self._move: tuple[np.ndarray, np.ndarray, float, _PathProfile] | None = None
        self._index_until = 0.0
        self.settle_until = -math.inf
        self.enabled = False
        self.homed = False
        self.fault_reason: str | None = None
        self.estop = False
        self.watchdog = False
        self.tripped = np.zeros(5, dtype=bool)
        self.wdg_s = WDG_DEFAULT_MS / 1000.0
        self.t_last_frame = self.t
        self._off_at_rest = False
        self.max_enabled_gap_s = 0.0  # longest time without a valid frame while enabled (watchdog margin)
        self.stalled = np.zeros(5, dtype=bool)
        self.stall_pos = np.zeros(5)
        self._rng = random.Random(self.faults.seed + 1)
        self._pending: list[tuple[float, str, int]] = []
        f = self.faults
        if f.stall_axis is not None:
            self._pending.append((self.t0 + f.stall_after_s, "stall", AXIS_INDEX[f.stall_axis]))
        if f.fault_at_s is not None:
            self._pending.append((self.t0 + f.fault_at_s, "fault", -1))
        if f.limit_axis is not None:
            self._pending.append((self.t0 + f.limit_at_s, "limit", AXIS_INDEX[f.limit_axis]))
        self._pending.sort()
        self._last: tuple[int, bytes, bytes] | None = None
        # counters / logs for tests and benchmarks
        self.executed: deque = deque(maxlen=log_limit)  # (t, seq, verb, args) of executed commands
        self.executed_count = 0
        self.frames_valid = 0
        self.frames_dropped = 0
        self.cache_hits = 0
        self.limit_violations = 0
        self.watchdog_fires = 0

    # ---- time integration ------------------------------------------------------------------
    def _next_event(self, t_target: float) -> float:
        t = t_target
        if self.enabled and self.fault_reason is None:
            t = min(t, self.t_last_frame + self.wdg_s)
        if self.mode == "ramp" and math.isfinite(self.t_exp):
            t = min(t, self.t_exp)
        if self.mode in ("move", "homing_move") and self._move is not None:
            t = min(t, self._move[2] + self._move[3].T)
        if self.mode == "homing_index":
            t = min(t, self._index_until)
        if self.settle_until > self.t:
            t = min(t, self.settle_until)
        if self._pending:
            t = min(t, self._pending[0][0])
        if self.stalled.any() and self._in_motion():
            t = min(t, self.t + 0.005)
        return max(t, self.t)

    def _integrate(self, t_new: float) -> None:
        dt = t_new - self.t
        if dt <= 0:
            return
        if self.mode in ("move", "homing_move") and self._move is not None:
            q0, dq, tm0, prof = self._move
            s, sd = prof.at(t_new - tm0)
            self.p = q0 + s * dq
            self.v = sd * dq
        elif self.mode == "ramp":
            a = self.kin.a_max
            if np.any(self.v != 0) or np.any(self.vt != 0):
                self.p, self.v = _ramp(self.p, self.v, self.vt, a, dt)
        self.t = t_new

    def _events(self) -> None:
        t = self.t
        if self.enabled and self.fault_reason is None and t >= self.t_last_frame + self.wdg_s - _EPS_T:
            self.watchdog = True
            self.watchdog_fires += 1
            self.max_enabled_gap_s = max(self.max_enabled_gap_s, t - self.t_last_frame)
            self._latch("WATCHDOG")
            self._off_at_rest = True  # the host is gone: drives off once the controlled stop ended
        if self.mode == "ramp" and t >= self.t_exp - _EPS_T:
            self.vt = np.zeros(5)
            self.t_exp = math.inf
        if self.mode in ("move", "homing_move") and self._move is not None:
            q0, dq, tm0, prof = self._move
            if t >= tm0 + prof.T - _EPS_T:
                self.p = q0 + dq
                self.v = np.zeros(5)
                self._move = None
                if self.mode == "homing_move":
                    self.mode = "homing_index"
                    self._index_until = t + HOMING_INDEX_S
                else:
                    self.mode = "ramp"
                    self.vt = np.zeros(5)
                    self.settle_until = t + self.config.settling_time_s
        if self.mode == "homing_index" and t >= self._index_until - _EPS_T:
            self.mode = "ramp"
            self.homed = True
        while self._pending and self._pending[0][0] <= t + _EPS_T:
            _, kind, axis = self._pending.pop(0)
            if kind == "stall":
                self.stalled[axis] = True
                self.stall_pos[axis] = self.p[axis]
            elif kind == "fault":
                self._latch("INJECTED")
            elif kind == "limit":
                self.tripped[axis] = True
                self._latch(f"LIMIT_{AXES[axis].upper()}")
        if self.stalled.any():
            err = np.abs(self.p - self.stall_pos)
            bad = self.stalled & (err > FOLLOWING_ERROR)
            if bad.any():
                self.p[self.stalled] = self.stall_pos[self.stalled]
                self.v[self.stalled] = 0.0
                self._latch(f"STALL_{AXES[int(np.argmax(bad))].upper()}")
            elif not self._in_motion():
                self.p[self.stalled] = self.stall_pos[self.stalled]
        if self._off_at_rest and not self._in_motion():
            self.enabled = False
            self._off_at_rest = False
        # travel-limit backstop (never reached when the accept checks are right)
        lo, hi = self.kin.q_min, self.kin.q_max
        tol = self.kin.resolution * 0.5
        over = (self.p < lo - tol) | (self.p > hi + tol)
        if over.any():
            self.limit_violations += int(over.sum())
            self.p = np.clip(self.p, lo, hi)
            self.v[over] = 0.0
            self.tripped |= over
            self._latch(f"LIMIT_{AXES[int(np.argmax(over))].upper()}")

    def advance(self, t_target: float | None = None) -> None:
        """Integrate the motion up to ``t_target`` (default ``clock.now()``)."""
        with self.lock:
            t_target = self.clock.now() if t_target is None else t_target
            for _ in range(100_000):
                if self.t >= t_target:
                    break
                t_next = self._next_event(t_target)
                if t_next <= self.t:  # an event due now
                    t_next = min(t_target, self.t + 1e-9)
                self._integrate(t_next)
                self._events()
            self._events()

    # ---- state helpers ---------------------------------------------------------------------
    def _in_motion(self) -> bool:
        return (self.mode != "ramp" or bool(np.any(self.v != 0)) or bool(np.any(self.vt != 0)))

    def moving(self) -> bool:
        return self._in_motion() or self.settle_until > self.t

    def _to_ramp_stop(self) -> None:
        """Controlled stop from the current motion."""
        if self.mode in ("move", "homing_move"):
            self._move = None
        self.mode = "ramp"
        self.vt = np.zeros(5)
        self.t_exp = math.inf

    def _halt(self) -> None:
        """Immediate stop (e-stop, disable)."""
        self._to_ramp_stop()
        self.v = np.zeros(5)
        self.settle_until = -math.inf

    def _latch(self, reason: str) -> None:
        if self.fault_reason is None:
            self.fault_reason = reason
        self._to_ramp_stop()

    def executed_log(self) -> list[tuple]:
        """A copy of ``executed`` ((t, seq, verb, args) per executed command), thread-safe."""
        with self.lock:
            return list(self.executed)

    def actual_q(self) -> np.ndarray:
        """True (unquantised) joint position, stalled axes where they stuck."""
        with self.lock:
            q = self.p.copy()
            q[self.stalled] = self.stall_pos[self.stalled]
            return q

    def encoder_q(self) -> np.ndarray:
        return self.kin.quantize(self.actual_q())

    def at_limit(self) -> np.ndarray:
        q = self.actual_q()
        tol = self.kin.resolution * 0.5
        return (q <= self.kin.q_min + tol) | (q >= self.kin.q_max - tol) | self.tripped

    def status_bits(self) -> int:
        bits = 0
        for flag, bit in ((self.enabled, P.BIT_ENABLED), (self.homed, P.BIT_HOMED), (self.moving(), P.BIT_MOVING),
                          (self.fault_reason is not None, P.BIT_FAULT), (self.estop, P.BIT_ESTOP),
                          (self.watchdog, P.BIT_WATCHDOG),
                          (self.mode in ("homing_move", "homing_index"), P.BIT_HOMING)):
            if flag:
                bits |= 1 << bit
        for i, lim in enumerate(self.at_limit()):
            if lim:
                bits |= 1 << (P.BIT_LIMIT0 + i)
        return bits

    # ---- protocol --------------------------------------------------------------------------
    def handle_line(self, line: bytes, t: float | None = None) -> bytes | None:
        """One received line -> the reply line, or ``None`` (dropped: bad CRC / garbage)."""
        with self.lock:
            self.advance(t)
            frame = P.decode_frame(line)
            if frame is None or frame.start != ">":
                self.frames_dropped += 1
                return None
            self.frames_valid += 1
            if self.enabled:
                self.max_enabled_gap_s = max(self.max_enabled_gap_s, self.t - self.t_last_frame)
            self.t_last_frame = self.t
            if self._last is not None and self._last[0] == frame.seq and self._last[1] == frame.body:
                self.cache_hits += 1
                return self._last[2]
            cmd = P.parse_command(frame)
            if isinstance(cmd, P.CommandError):
                reply = P.encode_err(cmd.seq, cmd.code, cmd.text)
            elif cmd.verb in self.faults.fail_verbs and self._rng.random() < self.faults.fail_p:
                reply = P.encode_err(cmd.seq, self.faults.fail_code, f"injected failure of {cmd.verb}")
            else:
                reply = self.execute(cmd)
            if getattr(cmd, "verb", "") != "PING":  # a heartbeat between a request and its retry must
                self._last = (frame.seq, frame.body, reply)  # not turn the retry into a second execution
            return reply

    def execute(self, cmd: P.Command) -> bytes:
        """Run a parsed command at the device's current time ``self.t`` (no cache, no CRC; call
        :meth:`advance` first): the reply line."""
        with self.lock:
            code_text = self._check_and_run(cmd)
            if isinstance(code_text, tuple) and code_text and code_text[0] in P.ERROR_CODES:
                return P.encode_err(cmd.seq, code_text[0], code_text[1])
            self.executed.append((self.t, cmd.seq, cmd.verb, cmd.args))
            self.executed_count += 1
            return P.encode_ok(cmd.seq, code_text)

    def _ready(self, need_home: bool = True) -> tuple[str, str] | None:
        if self.fault_reason is not None:
            return (P.E_FAULT, f"fault latched: {self.fault_reason} (CLR, then HOME)")
        if not self.enabled:
            return (P.E_NOTENA, "drives not enabled (ENA 1)")
        if need_home and self.mode in ("homing_move", "homing_index"):
            return (P.E_BUSY, "homing in progress")
        if need_home and not self.homed:
            return (P.E_NOTHOMED, "not homed (HOME)")
        return None

    def _check_and_run(self, cmd: P.Command):  # noqa: C901 - one branch per verb
        verb, args, kin = cmd.verb, cmd.args, self.kin
        if verb == "ID?":
            return [self.config.model.replace(" ", "_"), FIRMWARE, P.PROTOCOL_VERSION]
        if verb == "PING":
            return []
        if verb == "POS?":
            return P.q_to_wire(self.encoder_q())
        if verb == "STAT?":
            return [self.status_bits(), self.fault_reason or "NONE"]
        if verb == "LIM?":
            lims = []
            for lo, hi in zip(P.q_to_wire(kin.q_min), P.q_to_wire(kin.q_max), strict=True):
                lims += [lo, hi]
            vt, vr = P.q_to_wire(kin.v_max)[2:4]
            at, ar = P.q_to_wire(kin.a_max)[2:4]
            return lims + [vt, vr, at, ar]
        if verb == "WDG?":
            return [int(round(self.wdg_s * 1000))]
        if verb == "WDG":
            ms = args[0]
            if not WDG_RANGE_MS[0] <= ms <= WDG_RANGE_MS[1]:
                return (P.E_BADARG, f"WDG {ms} outside {WDG_RANGE_MS[0]}..{WDG_RANGE_MS[1]} ms")
            self.wdg_s = ms / 1000.0
            return [ms]
        if verb == "STOP":
            if self.mode in ("homing_move", "homing_index"):
                self.homed = False
            self._to_ramp_stop()
            return []
        if verb == "ESTOP":
            self._halt()
            self.enabled = False
            self.estop = True
            self.fault_reason = self.fault_reason or "ESTOP"
            return []
        if verb == "CLR":
            if self._in_motion():
                return (P.E_BUSY, "still stopping")
            if self.fault_reason is not None or self.estop or self.watchdog:
                # a watchdog stop is a controlled stop under power: the encoders kept counting, so
                # the homing stays valid; any other fault (e-stop, stall, limit) needs a new homing
                comms_only = (self.fault_reason == "WATCHDOG" and not self.estop and not self.tripped.any()
                              and not self.stalled.any())
                self.fault_reason = None
                self.estop = self.watchdog = False
                self.tripped[:] = False
                self.homed = self.homed and comms_only
                self.enabled = False
            return []
        if verb == "ENA":
            if args[0] not in (0, 1):
                return (P.E_BADARG, "ENA takes 0 or 1")
            if args[0] == 0:
                if self.mode in ("homing_move", "homing_index"):
                    self.homed = False
                self._halt()
                self.enabled = False
                return []
            if self.fault_reason is not None:
                return (P.E_FAULT, f"fault latched: {self.fault_reason} (CLR, then HOME)")
            self.enabled = True
            return []
        if verb == "HOME":
            err = self._ready(need_home=False)
            if err:
                return err
            if self._in_motion():
                return (P.E_BUSY, "moving")
            self.homed = False
            target = np.asarray(self.config.home_position, float)
            self._start_move(target, HOMING_SPEED_FRACTION, homing=True)
            return []
        if verb == "MOVA":
            target = P.q_from_wire(args[:5])
            vmax_nm_s = args[5]
            if vmax_nm_s < 0:
                return (P.E_BADARG, "VMAX must be >= 0 (0: the maximum speed)")
            err = self._ready()
            if err:
                return err
            if self._in_motion():
                return (P.E_BUSY, "moving (STOP or wait)")
            inside = kin.within_limits(target)
            if not inside.all():
                ax = AXES[int(np.argmin(inside))]
                return (P.E_LIMIT, f"target {ax} outside the travel limits")
            frac = 1.0 if vmax_nm_s == 0 else min(1.0, vmax_nm_s * 1e-6 / kin.v_max[0])
            self._start_move(target, frac, homing=False)
            return []
        if verb == "VEL":
            qdot = P.q_from_wire(args[:5])
            ttl_ms = args[5]
            if not 1 <= ttl_ms <= P.MAX_TTL_MS:
                return (P.E_BADARG, f"TTL {ttl_ms} ms outside 1..{P.MAX_TTL_MS}")
            err = self._ready()
            if err:
                return err
            if self.mode != "ramp":
                return (P.E_BUSY, "a move or homing is in progress (STOP first)")
            over = np.abs(qdot) > kin.v_max * (1 + 1e-9)
            if over.any():
                return (P.E_LIMIT, f"speed of {AXES[int(np.argmax(over))]} above the maximum")
            ttl = ttl_ms / 1000.0
            a = kin.a_max
            p_brake = self.p + self.v * np.abs(self.v) / (2 * a)
            p1, v1 = _ramp(self.p, self.v, qdot, a, ttl)
            p_stop = p1 + v1 * np.abs(v1) / (2 * a)
            inside = kin.within_limits(p_brake) & kin.within_limits(p_stop)
            moving_axes = (qdot != 0) | (self.v != 0)
            bad = ~inside & moving_axes
            if bad.any():
                return (P.E_LIMIT, f"{AXES[int(np.argmax(bad))]} would leave the travel limits")
            self.vt = qdot
            self.t_exp = self.t + ttl
            self.settle_until = -math.inf
            return []
        return (P.E_UNKNOWN, f"unknown verb {verb}")  # pragma: no cover - parse_command filters

    def _start_move(self, target: np.ndarray, frac: float, homing: bool) -> None:
        q0 = self.actual_q()
        dq = target - q0
        kin = self.kin
        moving = np.abs(dq) > 1e-12
        self.settle_until = -math.inf
        if not moving.any():
            self._move = None
            self.p = target.copy()
            if homing:
                self.mode = "homing_index"
                self._index_until = self.t + HOMING_INDEX_S
            else:
                self.mode = "ramp"
            return
        vs = float(np.min(kin.v_max[moving] * frac / np.abs(dq[moving])))
        acc = float(np.min(kin.a_max[moving] / np.abs(dq[moving])))
        self.p = q0
        self.v = np.zeros(5)
        self._move = (q0, dq, self.t, _PathProfile(vs, acc))
        self.mode = "homing_move" if homing else "move"

    def move_duration(self, q_from: np.ndarray, q_to: np.ndarray, frac: float = 1.0) -> float:
        """Duration of a ``MOVA`` from ``q_from`` to ``q_to`` without settling (for planners)."""
        dq = np.asarray(q_to, float) - np.asarray(q_from, float)
        moving = np.abs(dq) > 1e-12
        if not moving.any():
            return 0.0
        vs = float(np.min(self.kin.v_max[moving] * frac / np.abs(dq[moving])))
        acc = float(np.min(self.kin.a_max[moving] / np.abs(dq[moving])))
        return _PathProfile(vs, acc).T
