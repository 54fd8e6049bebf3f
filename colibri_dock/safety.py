"""The safety layer: every motion of any planner goes through :class:`SafetyLayer`.

Checks (stable names in ``SafetyViolation.check`` and ``SafetyEvent.check``):

============================  ============================================================
``nonfinite``                 a NaN / inf in a command
``ttl``                       velocity command without a TTL in (0, ``max_ttl_s``] (<= 0.1 s)
``estop_latched``             motion while the e-stop is latched (until ``clear()`` + ``home()``)
``fault_latched``             motion while the layer holds a fault (``reset()`` / ``clear()``)
``robot_fault``               the robot reports a fault / e-stop / watchdog
``not_ready``                 the robot is not enabled or not homed
``velocity``                  joint speed above ``max_velocity_mm_s`` / ``max_velocity_rad_s``
``tip_speed``                 tool-tip speed above ``max_tip_speed_mm_s``
``acceleration``              speed change per time above ``max_acceleration_*``
``step``                      one command moving more than ``max_step_*`` (velocity: |qdot| ttl;
                              move: ``max_move_*`` when set)
``workspace``                 commanded position (move target; ``q + qdot ttl``) outside the
                              soft limits
``predicted_workspace``       predicted rest position (``q + qdot ttl`` + braking distance at
                              the robot's deceleration) outside the soft limits
``insertion_depth``           tip deeper than ``max_insertion_depth_mm`` along the insertion
                              direction beyond the reference (``set_insertion_reference``)
``insertion_lateral``         tip, once past the entry plane, farther than
                              ``inserted_lateral_tolerance_mm`` from the insertion line
``insertion_tilt``            tool axis, once past the entry plane, tilted more than
                              ``inserted_tilt_tolerance_rad`` from the insertion direction
``move_incomplete``           a guarded move (``guarded_move``) did not end at rest on its
                              target within its time
``exception``                 any exception inside the layer or the robot (``RobotError`` ...)
============================  ============================================================

Point-to-point motion outside the planner (the start pose of ``run``, ``calibrate record``'s
pose set, ``robot move``) uses :meth:`SafetyLayer.guarded_move`: ``move_to``'s checks at
``guarded_move_speed_mm_s``, then a wait that watches for faults, the operator's stop
(``should_stop``) and the arrival. :meth:`SafetyLayer.home` checks the homing path (target in
the soft limits, insertion limits) and the device's homing speed against the caps first.
A ``should_stop`` that fires ends the motion in a commanded stop and :class:`MotionStopped`
(not a violation: nothing latches).

A violation records a :class:`SafetyEvent` (``kind="violation"``), commands a controlled stop
(an e-stop if the stop fails), latches the layer's fault and raises :class:`SafetyViolation`.
Non-violations are recorded too: ``kind="stale"`` (perception older than
``max_perception_age_s``: the command is replaced by a stop, nothing raised), ``"clamp"``
(``rate_policy: clamp``: a rate cap scaled the command down), ``"estop"``.

``SafetyConfig`` sits under ``safety:`` in ``configs/dock/default.yaml``; every key has a
default, so an empty section works. Units: mm, rad, s.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import Field

from colibri_core.config import StrictModel
from colibri_core.schemas import AxisLimits
from colibri_dock.clock import Clock, WallClock
from colibri_dock.robot import protocol as P  # noqa: N812
from colibri_dock.robot.base import Robot, RobotError, RobotState

TRANSLATION = np.array([True, True, True, False, False])


class SafetyConfig(StrictModel):
    """Keys of the ``safety:`` section (defaults in brackets are the model's).

    * ``workspace_margin_mm`` [0.5], ``workspace_margin_rad`` [0.02]: soft limits = the robot's
      travel limits shrunk by these margins; ``soft_limits`` (same keys as ``robot.yaml``'s
      ``limits``) narrows them further.
    * ``max_velocity_mm_s`` [4.0], ``max_velocity_rad_s`` [0.35]: per-axis joint speed caps.
    * ``max_tip_speed_mm_s`` [5.0]: tool-tip speed cap (translation + tilt about the stage).
    * ``max_acceleration_mm_s2`` [40], ``max_acceleration_rad_s2`` [4]: per-axis change of the
      commanded speed per time between velocity commands (time at least ``accel_min_dt_s`` [0.02];
      after the previous command expired the change from rest counts over ``accel_min_dt_s``).
    * ``max_step_mm`` [0.3], ``max_step_rad`` [0.025]: per-cycle step |qdot| ttl of one command.
    * ``max_move_mm`` / ``max_move_rad`` [none]: per-axis distance of one ``move_to``.
    * ``max_ttl_s`` [0.1]: the longest TTL of a velocity command (at most 0.1 s).
    * ``max_perception_age_s`` [0.35]: older perception -> stop instead of the command (above the
      planner's ``perception.stale_after_s``, 0.3: a 10 Hz perception's latency + period + a cycle).
    * ``max_insertion_depth_mm`` [8.0], ``inserted_lateral_tolerance_mm`` [0.3],
      ``inserted_tilt_tolerance_rad`` [0.05]: insertion limits relative to the reference.
    * ``rate_policy`` [stop]: ``stop`` makes rate caps (velocity, tip speed, acceleration, step)
      violations; ``clamp`` scales the command down instead and records a ``clamp`` event.
    * ``path_samples`` [16]: points checked along a move for the insertion limits.
    * ``guarded_move_speed_mm_s`` [2.0]: translation speed of ``guarded_move`` (bring-up and
      bench moves; at most ``max_velocity_mm_s``), tilts at the same fraction of theirs.
    * ``guarded_move_timeout_s`` [60]: a guarded move not at rest by then: ``move_incomplete``.
    * ``state_max_age_s`` [0.0]: a command reuses the robot state this layer read (``state()``)
      if it is at most this old instead of reading it again; 0 reuses it only when no time has
      passed (same ``SimClock`` instant), which saves two round trips per simulated cycle.
    """

    workspace_margin_mm: float = Field(0.5, ge=0.0, le=10.0)
    workspace_margin_rad: float = Field(0.02, ge=0.0, le=0.5)
    soft_limits: AxisLimits | None = None
    max_velocity_mm_s: float = Field(4.0, gt=0.0, le=100.0)
    max_velocity_rad_s: float = Field(0.35, gt=0.0, le=10.0)
    max_tip_speed_mm_s: float = Field(5.0, gt=0.0, le=100.0)
    max_acceleration_mm_s2: float = Field(40.0, gt=0.0, le=10000.0)
    max_acceleration_rad_s2: float = Field(4.0, gt=0.0, le=1000.0)
    accel_min_dt_s: float = Field(0.02, gt=0.0, le=1.0)
    max_step_mm: float = Field(0.3, gt=0.0, le=10.0)
    max_step_rad: float = Field(0.025, gt=0.0, le=1.0)
    max_move_mm: float | None = Field(None, gt=0.0)
    max_move_rad: float | None = Field(None, gt=0.0)
    max_ttl_s: float = Field(0.1, gt=0.0, le=0.1)
    max_perception_age_s: float = Field(0.35, gt=0.0, le=10.0)
    max_insertion_depth_mm: float = Field(8.0, ge=0.0, le=30.0)
    inserted_lateral_tolerance_mm: float = Field(0.3, gt=0.0, le=5.0)
    inserted_tilt_tolerance_rad: float = Field(0.05, gt=0.0, le=1.0)
    rate_policy: Literal["stop", "clamp"] = "stop"
    path_samples: int = Field(16, ge=2, le=1000)
    guarded_move_speed_mm_s: float = Field(2.0, gt=0.0, le=100.0)
    guarded_move_timeout_s: float = Field(60.0, gt=0.0, le=600.0)
    state_max_age_s: float = Field(0.0, ge=0.0, le=0.05)


def _plain(x):
    """A JSON-able copy of a command argument for the event log (never raises)."""
    try:
        if x is None or isinstance(x, int | float | str):
            return x
        return np.asarray(x, dtype=float).tolist()
    except Exception:  # noqa: BLE001
        return repr(x)[:200]


class SafetyViolation(RuntimeError):  # noqa: N818 - the name is the contract
    """A safety check fired; the layer has already commanded a stop and latched a fault."""

    def __init__(self, check: str, message: str) -> None:
        super().__init__(f"safety: {check}: {message}")
        self.check = check
        self.message = message


class MotionStopped(RuntimeError):  # noqa: N818 - it is not an error of the layer
    """A guarded motion was stopped on request (``should_stop``); a stop was commanded."""


@dataclass
class SafetyEvent:
    t: float
    check: str
    kind: str  # "violation" | "stale" | "clamp" | "estop" | "stop_failed"
    message: str
    command: dict = field(default_factory=dict)


@dataclass
class InsertionReference:
    """Entry point (tip position, base frame, mm) and insertion direction (unit) of the trocar."""

    entry_point: np.ndarray
    direction: np.ndarray


class SafetyLayer:
    """Wraps a :class:`Robot`; the planner calls ``move_to``/``velocity``/``stop`` here only."""

    def __init__(self, robot: Robot, config: SafetyConfig | None = None, clock: Clock | None = None) -> None:
        self.robot = robot
        self.config = config or SafetyConfig()
        self.clock = clock or getattr(robot, "clock", None) or WallClock()
        self.kin = robot.kinematics
        c = self.config
        margin = np.where(TRANSLATION, c.workspace_margin_mm, c.workspace_margin_rad)
        lo, hi = self.kin.q_min + margin, self.kin.q_max - margin
        if c.soft_limits is not None:
            slo, shi = c.soft_limits.as_arrays()
            lo, hi = np.maximum(lo, slo), np.minimum(hi, shi)
        if np.any(lo >= hi):
            raise ValueError("safety soft limits are empty (margins or soft_limits too tight for the robot limits)")
        self.q_lo, self.q_hi = lo, hi
        self.v_cap = np.where(TRANSLATION, c.max_velocity_mm_s, c.max_velocity_rad_s)
        self.a_cap = np.where(TRANSLATION, c.max_acceleration_mm_s2, c.max_acceleration_rad_s2)
        self.step_cap = np.where(TRANSLATION, c.max_step_mm, c.max_step_rad)
        self.events: list[SafetyEvent] = []
        self.fault: str | None = None
        self.estop_latched = False
        self._cleared_since_estop = False
        self._prev_qdot = np.zeros(5)
        self._prev_t = -math.inf
        self._prev_ttl = 0.0
        self.reference: InsertionReference | None = None
        self.last_state: RobotState | None = None

    # ---- bookkeeping ---------------------------------------------------------------------
    @property
    def violations(self) -> list[SafetyEvent]:
        return [e for e in self.events if e.kind == "violation"]

    def counts(self) -> dict[str, int]:
        """Number of events per ``kind:check`` (e.g. ``{"violation:workspace": 1}``)."""
        out: dict[str, int] = {}
        for e in self.events:
            key = f"{e.kind}:{e.check}"
            out[key] = out.get(key, 0) + 1
        return out

    def _record(self, check: str, kind: str, message: str, command: dict | None = None) -> SafetyEvent:
        ev = SafetyEvent(self.clock.now(), check, kind, message, command or {})
        self.events.append(ev)
        return ev

    def _safe_stop(self) -> None:
        self.last_state = None
        try:
            self.robot.stop()
        except Exception as exc:  # noqa: BLE001 - escalate to an e-stop
            self._record("stop", "stop_failed", f"stop failed: {type(exc).__name__}: {exc}")
            with contextlib.suppress(Exception):
                self.robot.estop()
        self._prev_qdot = np.zeros(5)

    def _violate(self, check: str, message: str, command: dict | None = None, latch: bool = True):
        self._record(check, "violation", message, command)
        if latch and self.fault is None:
            self.fault = f"{check}: {message}"
        self._safe_stop()
        raise SafetyViolation(check, message)

    def _guarded(self, name: str, fn, command: dict | None = None):
        try:
            return fn()
        except SafetyViolation:
            raise
        except Exception as exc:  # noqa: BLE001 - ANY exception -> stop + FAULT
            try:
                self._violate("exception", f"{name}: {type(exc).__name__}: {exc}", command)
            except SafetyViolation as sv:
                raise sv from exc

    # ---- robot state -----------------------------------------------------------------------
    def state(self) -> RobotState:
        """The robot's state (exceptions -> stop + FAULT, like every call here)."""
        def run():
            st = self.robot.state()
            self.last_state = st
            return st
        return self._guarded("state", run)

    def _ready_state(self, command: dict) -> RobotState:
        st = self.last_state
        age = self.clock.now() - st.timestamp if st is not None else math.inf
        if st is None or not 0.0 <= age <= self.config.state_max_age_s:
            st = self.robot.state()
            self.last_state = st
        if st.estop:
            self.estop_latched = True
            self._cleared_since_estop = False
        if st.fault or st.estop or st.watchdog:
            self._violate("robot_fault", f"robot reports a fault: {st.fault_reason or 'e-stop/watchdog'}", command)
        if not (st.enabled and st.homed):
            why = ", ".join(w for w, bad in (("drives not enabled", not st.enabled), ("not homed", not st.homed))
                            if bad)
            self._violate("not_ready", f"robot not ready ({why})", command)
        return st

    def _check_latches(self, command: dict) -> None:
        if self.estop_latched:
            self._violate("estop_latched", "e-stop latched: clear() then home()", command, latch=False)
        if self.fault is not None:
            self._violate("fault_latched", f"fault latched ({self.fault}): reset() or clear()", command, latch=False)

    # ---- geometry --------------------------------------------------------------------------
    def set_insertion_reference(self, q_entry: np.ndarray | None = None, *, entry_point: np.ndarray | None = None,
                                direction: np.ndarray | None = None) -> InsertionReference:
        """Set where insertion starts: either ``q_entry`` (joints with the tip at the entry point
        and the tool aligned with the insertion direction; the reference is that tip position
        and tool +Z) or ``entry_point`` (mm, base frame) and ``direction`` (insertion direction,
        base frame, = minus the trocar +Z). Depth is measured along ``direction`` from the
        entry point."""
        if q_entry is not None:
            T = self.kin.forward(np.asarray(q_entry, float))
            p, d = T[:3, 3], T[:3, 2]
        else:
            if entry_point is None or direction is None:
                raise ValueError("give q_entry, or entry_point and direction")
            p = np.asarray(entry_point, float).reshape(3)
            d = np.asarray(direction, float).reshape(3)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(d)) and np.linalg.norm(d) > 1e-9):
            raise ValueError("insertion reference must be finite with a non-zero direction")
        self.reference = InsertionReference(p.copy(), d / np.linalg.norm(d))
        return self.reference

    def clear_insertion_reference(self) -> None:
        self.reference = None

    def insertion(self, q: np.ndarray) -> tuple[float, float, float]:
        """(depth mm, lateral distance mm, axis angle rad) of joints q relative to the reference."""
        if self.reference is None:
            return -math.inf, 0.0, 0.0
        T = self.kin.forward(q)
        rel = T[:3, 3] - self.reference.entry_point
        depth = float(rel @ self.reference.direction)
        lateral = float(np.linalg.norm(rel - depth * self.reference.direction))
        angle = float(np.arccos(np.clip(T[:3, 2] @ self.reference.direction, -1.0, 1.0)))
        return depth, lateral, angle

    def _check_insertion(self, qs: list[np.ndarray], command: dict) -> None:
        if self.reference is None:
            return
        c = self.config
        for q in qs:
            depth, lateral, angle = self.insertion(q)
            if depth > c.max_insertion_depth_mm:
                self._violate("insertion_depth", f"depth {depth:.3f} mm > {c.max_insertion_depth_mm} mm", command)
            if depth > 0.0:
                if lateral > c.inserted_lateral_tolerance_mm:
                    self._violate("insertion_lateral", f"tip {lateral:.3f} mm off the insertion line at depth "
                                  f"{depth:.3f} mm (> {c.inserted_lateral_tolerance_mm} mm)", command)
                if angle > c.inserted_tilt_tolerance_rad:
                    self._violate("insertion_tilt", f"tool axis {math.degrees(angle):.2f} deg off the insertion "
                                  f"direction at depth {depth:.3f} mm", command)

    def _check_workspace(self, q: np.ndarray, q_now: np.ndarray, check: str, what: str, command: dict) -> None:
        # an axis already outside may only move back towards the inside
        bad_below = (q < self.q_lo) & ~((q_now < self.q_lo) & (q >= q_now))
        bad_above = (q > self.q_hi) & ~((q_now > self.q_hi) & (q <= q_now))
        bad = bad_below | bad_above
        if bad.any():
            i = int(np.argmax(bad))
            self._violate(check, f"{what} axis {'xyzab'[i]} = {q[i]:.4f} outside the soft limits "
                          f"[{self.q_lo[i]:.4f}, {self.q_hi[i]:.4f}]", command)

    def tip_speed(self, q: np.ndarray, qdot: np.ndarray) -> float:
        """Tool-tip speed (mm/s) at joints q for joint velocity qdot (finite difference)."""
        h = 1e-4
        p0 = self.kin.forward(q)[:3, 3]
        p1 = self.kin.forward(q + h * qdot)[:3, 3]
        return float(np.linalg.norm(p1 - p0) / h)

    # ---- motion ----------------------------------------------------------------------------
    def velocity(self, qdot: np.ndarray, ttl_s: float, perception_time: float | None = None) -> np.ndarray:
        """A joint velocity (mm/s, rad/s) for ``ttl_s`` (<= ``max_ttl_s``); returns what was commanded.

        ``perception_time``: timestamp (on this layer's clock) of the perception the command is
        based on; older than ``max_perception_age_s`` (or in the future) -> a stop is commanded
        instead and zeros returned. ``None``: the command does not depend on perception."""
        cmd = {"verb": "velocity", "qdot": _plain(qdot), "ttl_s": _plain(ttl_s),
               "perception_time": _plain(perception_time)}
        return self._guarded("velocity", lambda: self._velocity(qdot, ttl_s, perception_time, cmd), cmd)

    def _velocity(self, qdot, ttl_s, perception_time, cmd) -> np.ndarray:
        c = self.config
        if ttl_s is None:
            self._violate("ttl", "velocity command without a TTL", cmd)
        qdot = np.asarray(qdot, dtype=float).reshape(5)
        if not (np.all(np.isfinite(qdot)) and math.isfinite(ttl_s)
                and (perception_time is None or math.isfinite(perception_time))):
            self._violate("nonfinite", "non-finite velocity, TTL or perception time", cmd)
        if not 0.0 < ttl_s <= c.max_ttl_s + 1e-12:
            self._violate("ttl", f"TTL {ttl_s} s outside (0, {c.max_ttl_s}] s", cmd)
        self._check_latches(cmd)
        now = self.clock.now()
        if perception_time is not None:
            age = now - perception_time
            if age > c.max_perception_age_s or age < -0.01:
                self._record("stale_perception", "stale", f"perception {age * 1000:.0f} ms old "
                             f"(> {c.max_perception_age_s * 1000:.0f} ms): stop", cmd)
                self.last_state = None
                self.robot.stop()
                self._prev_qdot, self._prev_t, self._prev_ttl = np.zeros(5), now, ttl_s
                return np.zeros(5)
        st = self._ready_state(cmd)
        q = np.asarray(st.q, float)
        qdot = self._rate_caps(q, qdot, ttl_s, now, cmd)
        q_cmd = q + qdot * ttl_s
        a_dec = self.kin.a_max
        q_stop = q_cmd + np.sign(qdot) * qdot * qdot / (2.0 * a_dec)
        self._check_workspace(q_cmd, q, "workspace", "commanded", cmd)
        self._check_workspace(q_stop, q, "predicted_workspace", "predicted", cmd)
        self._check_insertion([q_cmd, q_stop], cmd)
        self.last_state = None  # the command changes the robot's flags
        self.robot.velocity(qdot, ttl_s)
        self._prev_qdot, self._prev_t, self._prev_ttl = qdot.copy(), now, ttl_s
        return qdot

    def _rate_caps(self, q, qdot, ttl_s, now, cmd) -> np.ndarray:
        c = self.config
        clamp = c.rate_policy == "clamp"
        checks = []
        # velocity
        ratio = np.max(np.abs(qdot) / self.v_cap)
        checks.append(("velocity", ratio, f"joint speed {ratio:.2f}x the cap"))
        tip = self.tip_speed(q, qdot)
        checks.append(("tip_speed", tip / c.max_tip_speed_mm_s, f"tip speed {tip:.3f} mm/s > {c.max_tip_speed_mm_s}"))
        step_ratio = np.max(np.abs(qdot) * ttl_s / self.step_cap)
        checks.append(("step", step_ratio, f"step {step_ratio:.2f}x the per-cycle cap"))
        scale = 1.0
        for name, r, msg in checks:
            if r > 1.0 + 1e-9:
                if not clamp:
                    self._violate(name, msg, cmd)
                self._record(name, "clamp", msg + " (scaled down)", cmd)
                scale = min(scale, 1.0 / r)
        qdot = qdot * scale
        # acceleration relative to the velocity still in effect
        in_effect = now <= self._prev_t + self._prev_ttl
        prev = self._prev_qdot if in_effect else np.zeros(5)
        dt = max(now - self._prev_t, c.accel_min_dt_s) if in_effect else c.accel_min_dt_s
        dv = qdot - prev
        a_ratio = float(np.max(np.abs(dv) / dt / self.a_cap))
        if a_ratio > 1.0 + 1e-9:
            msg = f"acceleration {a_ratio:.2f}x the cap"
            if not clamp:
                self._violate("acceleration", msg, cmd)
            self._record("acceleration", "clamp", msg + " (scaled down)", cmd)
            qdot = prev + dv / a_ratio
        return qdot

    def move_to(self, q: np.ndarray, v_max: float | None = None) -> float:
        """Absolute move to joints q (straight line in joint space) with translation speed at
        most ``v_max`` mm/s (default and ceiling: ``max_velocity_mm_s``; lowered further so the
        tilts stay within ``max_velocity_rad_s`` and the tip within ``max_tip_speed_mm_s``).
        Returns the speed actually commanded."""
        cmd = {"verb": "move_to", "q": _plain(q), "v_max": _plain(v_max)}
        return self._guarded("move_to", lambda: self._move_to(q, v_max, cmd), cmd)

    def _move_to(self, q, v_max, cmd) -> float:
        c = self.config
        target = np.asarray(q, dtype=float).reshape(5)
        if not np.all(np.isfinite(target)) or (v_max is not None and not math.isfinite(v_max)):
            self._violate("nonfinite", "non-finite move target or speed", cmd)
        if v_max is not None and v_max <= 0:
            self._violate("velocity", f"v_max {v_max} must be > 0", cmd)
        self._check_latches(cmd)
        st = self._ready_state(cmd)
        q_now = np.asarray(st.q, float)
        if v_max is not None and v_max > c.max_velocity_mm_s * (1 + 1e-9):
            msg = f"v_max {v_max} mm/s > {c.max_velocity_mm_s} mm/s"
            if c.rate_policy != "clamp":
                self._violate("velocity", msg, cmd)
            self._record("velocity", "clamp", msg + " (scaled down)", cmd)
        v = min(v_max if v_max is not None else c.max_velocity_mm_s, c.max_velocity_mm_s)
        dq = target - q_now
        if c.max_move_mm is not None and np.max(np.abs(dq[:3])) > c.max_move_mm:
            self._violate("step", f"move of {np.max(np.abs(dq[:3])):.3f} mm > max_move_mm {c.max_move_mm}", cmd)
        if c.max_move_rad is not None and np.max(np.abs(dq[3:])) > c.max_move_rad:
            self._violate("step", f"move of {np.max(np.abs(dq[3:])):.4f} rad > max_move_rad {c.max_move_rad}", cmd)
        self._check_workspace(target, q_now, "workspace", "target", cmd)
        samples = [q_now + s * dq for s in np.linspace(0.0, 1.0, c.path_samples)]
        self._check_insertion(samples[1:], cmd)
        # speed: tilts move at the fraction v / v_robot of their maximum (protocol MOVA VMAX)
        v_robot_t, v_robot_r = self.kin.v_max[0], self.kin.v_max[3]
        v = min(v, c.max_velocity_rad_s / v_robot_r * v_robot_t)
        moving = np.abs(dq) > 1e-12
        if moving.any():
            frac = min(1.0, v / v_robot_t)
            s_dot = float(np.min(self.kin.v_max[moving] * frac / np.abs(dq[moving])))  # peak path speed
            tip_max = max(self.tip_speed(qs, dq) for qs in samples) * s_dot
            if tip_max > c.max_tip_speed_mm_s:
                v *= c.max_tip_speed_mm_s / tip_max
        self.last_state = None
        self.robot.move_to(target, v)
        self._prev_qdot, self._prev_t, self._prev_ttl = np.zeros(5), self.clock.now(), 0.0
        return v

    def velocity_in_effect(self) -> tuple[np.ndarray, float, float]:
        """``(qdot, t, ttl_s)`` of the last velocity this layer passed (zeros after a stop or move),
        on its own clock: what the acceleration check of the next command compares against."""
        return self._prev_qdot.copy(), float(self._prev_t), float(self._prev_ttl)

    def stop(self) -> None:
        """Controlled stop (always allowed)."""
        self.last_state = None
        self._guarded("stop", self.robot.stop)
        self._prev_qdot = np.zeros(5)

    def estop(self) -> None:
        """E-stop: latched here and on the robot until ``clear()`` + ``home()``."""
        self.estop_latched = True
        self._cleared_since_estop = False
        self._record("estop", "estop", "e-stop commanded")
        self.last_state = None
        try:
            self.robot.estop()
        except Exception as exc:  # noqa: BLE001
            self._record("exception", "violation", f"estop: {type(exc).__name__}: {exc}")
            raise SafetyViolation("exception", f"e-stop command failed: {exc}") from exc

    def enable(self, on: bool = True) -> None:
        self.last_state = None
        self._guarded("enable", lambda: self.robot.enable(on))

    def clear(self) -> None:
        """``CLR`` on the robot and drop the layer's fault; homing is required afterwards."""
        self.last_state = None
        self._guarded("clear", self.robot.clear)
        self.fault = None
        self._cleared_since_estop = True

    def home(self, timeout_s: float = 30.0, should_stop=None) -> None:
        """Home the robot; completes the release of a latched e-stop after ``clear()``.

        Before ``HOME``: the robot must be enabled and report no fault, the homing target
        (``home_position``) must be inside the soft limits, the straight path to it must keep
        the insertion limits, and the device's homing speed (``HOMING_SPEED_FRACTION`` of the
        robot's maximum) must be within the speed and tip-speed caps. ``should_stop()`` true
        while homing: a stop and :class:`MotionStopped`."""
        cmd = {"verb": "home"}
        if self.estop_latched and not self._cleared_since_estop:
            self._violate("estop_latched", "e-stop latched: clear() before home()", cmd, latch=False)
        if self.fault is not None:
            self._violate("fault_latched", f"fault latched ({self.fault}): reset() or clear()", cmd, latch=False)
        self._guarded("home", lambda: self._check_homing(cmd), cmd)
        self.last_state = None
        try:
            self.robot.home(timeout_s, should_stop)
        except RobotError as exc:
            if exc.code != "STOPPED":
                self._violate("exception", f"home: RobotError: {exc}", cmd)
            self._safe_stop()
            raise MotionStopped("homing stopped on request (not homed)") from None
        except Exception as exc:  # noqa: BLE001 - like every call here: stop + FAULT
            self._violate("exception", f"home: {type(exc).__name__}: {exc}", cmd)
        if self.estop_latched:
            self.estop_latched = False
        self._cleared_since_estop = False

    def _check_homing(self, cmd: dict) -> None:
        st = self.robot.state()
        if st.fault or st.estop or st.watchdog:
            self._violate("robot_fault", f"robot reports a fault: {st.fault_reason or 'e-stop/watchdog'}", cmd)
        if not st.enabled:
            self._violate("not_ready", "robot not enabled: homing needs the drives on", cmd)
        q_now = np.asarray(st.q, float)
        target = np.asarray(self.kin.config.home_position, float)
        self._check_workspace(target, q_now, "workspace", "homing target", cmd)
        dq = target - q_now
        samples = [q_now + s * dq for s in np.linspace(0.0, 1.0, self.config.path_samples)]
        self._check_insertion(samples[1:], cmd)
        v_home = P.HOMING_SPEED_FRACTION * self.kin.v_max
        over = v_home > self.v_cap * (1 + 1e-9)
        if over.any():
            i = int(np.argmax(over))
            self._violate("velocity", f"the device homes axis {'xyzab'[i]} at {v_home[i]:.3f}, above the cap "
                          f"{self.v_cap[i]:.3f}", cmd)
        moving = np.abs(dq) > 1e-12
        if moving.any():
            s_dot = float(np.min(v_home[moving] / np.abs(dq[moving])))
            tip = max(self.tip_speed(q, dq) for q in samples) * s_dot
            if tip > self.config.max_tip_speed_mm_s * (1 + 1e-9):
                self._violate("tip_speed", f"homing moves the tip at {tip:.2f} mm/s > "
                              f"{self.config.max_tip_speed_mm_s} mm/s", cmd)

    def guarded_move(self, q: np.ndarray, v_max: float | None = None, timeout_s: float | None = None,
                     should_stop=None, poll_s: float = 0.02) -> RobotState:
        """A point-to-point move through every check of :meth:`move_to` at
        ``guarded_move_speed_mm_s`` (or ``v_max``, at most the cap), then wait until it is at
        rest: a fault on the way -> ``robot_fault``; not at rest within ``timeout_s`` (default
        ``guarded_move_timeout_s``) or off target -> ``move_incomplete``; ``should_stop()``
        true -> a stop and :class:`MotionStopped`. Returns the final state."""
        c = self.config
        v = min(c.guarded_move_speed_mm_s, c.max_velocity_mm_s) if v_max is None else v_max  # move_to checks it
        target = np.asarray(q, dtype=float).reshape(5)
        self.move_to(target, v)
        cmd = {"verb": "guarded_move", "q": _plain(q), "v_max": _plain(v)}
        timeout = c.guarded_move_timeout_s if timeout_s is None else timeout_s
        t_end = self.clock.now() + timeout
        while True:
            st = self.state()
            if st.fault or st.estop or st.watchdog:
                self._violate("robot_fault", f"robot faulted during the move: {st.fault_reason or 'fault'}", cmd)
            if not st.moving:
                break
            if should_stop is not None and should_stop():
                self._safe_stop()
                raise MotionStopped("move stopped on request")
            if self.clock.now() >= t_end:
                self._violate("move_incomplete", f"move not at rest after {timeout:.1f} s", cmd)
            self.clock.sleep(poll_s)
        cfg = self.kin.config
        tol = np.array([cfg.position_tolerance_mm] * 3 + [cfg.tilt_tolerance_rad] * 2) * 10 + self.kin.resolution
        err = np.abs(np.asarray(st.q, float) - target)
        if np.any(err > tol):
            i = int(np.argmax(err / tol))
            self._violate("move_incomplete", f"robot stopped off target on axis {'xyzab'[i]} (|error| "
                          f"{err[i]:.4g}, tolerance {tol[i]:.3g})", cmd)
        return st

    def reset(self) -> None:
        """Drop the layer's latched fault after a software violation (the robot has no latched
        fault itself); otherwise use ``clear()`` + ``home()``."""
        if self.estop_latched:
            raise SafetyViolation("estop_latched", "e-stop latched: clear() then home()")
        st = self.state()
        if st.fault or st.estop or st.watchdog:
            raise SafetyViolation("robot_fault", f"robot fault latched ({st.fault_reason}): clear() then home()")
        self.fault = None
