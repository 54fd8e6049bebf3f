"""The bench-rig runtime (``colibri-dock run``) and the command executor shared with ``sim``."""

from __future__ import annotations

import numpy as np

from colibri_dock.planner import Command


def safety_violation_type() -> type[BaseException]:
    """The safety layer's ``SafetyViolation`` (imported lazily)."""
    from colibri_dock.safety import SafetyViolation

    return SafetyViolation


class CommandExecutor:
    """Executes a :class:`~colibri_dock.planner.Command` on the safety layer (``move_to``,
    ``velocity(qdot, ttl_s, perception_time=...)``, ``stop``). Exceptions propagate: a
    ``SafetyViolation`` or a ``RobotError`` is the caller's to handle (abort + stop)."""

    def __init__(self, safety, ttl_s: float, accel_margin: float = 0.9) -> None:
        self.safety = safety
        self.ttl_s = float(ttl_s)
        self.sent = 0
        self.accel_margin = accel_margin
        self._last_qdot = np.zeros(5)
        self._last_t = -np.inf
        self._last_ttl = 0.0
        self.shaped = 0

    def _shape(self, qdot: np.ndarray, ttl: float) -> np.ndarray:
        """Limit the change from the velocity still in effect to the safety layer's acceleration
        caps over the time actually elapsed since the last command (real-time loops jitter)."""
        a_cap = getattr(self.safety, "a_cap", None)
        clock = getattr(self.safety, "clock", None)
        if a_cap is None or clock is None:
            return qdot
        min_dt = float(getattr(getattr(self.safety, "config", None), "accel_min_dt_s", 0.02))
        now = clock.now()
        in_effect = now <= self._last_t + self._last_ttl
        prev = self._last_qdot if in_effect else np.zeros(5)
        dt = max(now - self._last_t, min_dt) if in_effect else min_dt
        dv = qdot - prev
        r = float(np.max(np.abs(dv) / (self.accel_margin * np.asarray(a_cap) * dt)))
        if r > 1.0:
            self.shaped += 1
            qdot = prev + dv / r
        self._last_qdot, self._last_t, self._last_ttl = qdot.copy(), now, ttl
        return qdot

    def execute(self, cmd: Command) -> None:
        if cmd.kind == "hold":
            return
        self.sent += 1
        if cmd.kind == "velocity":
            ttl = self.ttl_s if cmd.ttl_s is None else cmd.ttl_s
            qdot = self._shape(np.asarray(cmd.qdot, float), ttl)
            self.safety.velocity(qdot, ttl, perception_time=cmd.perception_time)
            return
        self._last_qdot, self._last_ttl = np.zeros(5), 0.0
        if cmd.kind == "move":
            if cmd.reference is not None:
                self.safety.set_insertion_reference(entry_point=np.asarray(cmd.reference["entry_point"], float),
                                                    direction=np.asarray(cmd.reference["direction"], float))
            self.safety.move_to(np.asarray(cmd.q_target, float), cmd.v_max)
        elif cmd.kind == "stop":
            self.safety.stop()
        else:
            raise ValueError(f"unknown command kind {cmd.kind!r}")
