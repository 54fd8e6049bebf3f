"""Faults injected into a simulated docking trial (``colibri-dock sim --faults SPEC``).

SPEC is a comma-separated list of ``NAME[:ARG][@T]`` (T: seconds after the trial start,
default 1.0):

* ``overspeed[@T]``: from T the planner's velocity commands are multiplied by 6 (a runaway
  planner) -> the safety layer's velocity cap must fire.
* ``jump[@T]``: at T one absolute move far outside the workspace is commanded -> the
  workspace limit check must fire.
* ``stale[@T]``: from T the camera delivers nothing and a faulty planner keeps re-sending its
  last velocity, stamped with the old perception time -> the stale-perception check must fire.
* ``deep:MM``: the configured insertion depth is MM (beyond the safety layer's maximum) -> the
  insertion-depth check must fire.
* ``noncompliant_ttl[@T]``: velocity commands with a TTL above the protocol maximum -> the TTL
  check must fire.
* robot faults (the simulated device, :class:`~colibri_dock.robot.faults.FaultConfig`):
  ``stall:AXIS[@T]``, ``robot_fault[@T]``, ``link_loss[@T]``, ``limit:AXIS[@T]``.
* wrong-but-confident perception (oracle / noisy only; from T, default 0: the whole trial;
  :class:`~colibri_dock.perception.oracle.WrongPerception`): ``tep_bias:MM`` (the TEP reported MM
  beside the true one in the entry plane, in a direction drawn per trial; no hub found there),
  ``phantom:MM`` (the same, with the hub a trocar there would show), ``axis_flip`` (the axis
  mirrored about the camera ray), ``hub_scale:F`` (the hub's apparent size x F: a depth bias),
  ``fit_tilt:DEG`` (the trocar-model fit's axis DEG towards the line of sight from the views near
  the axis: a fit wrong from some views; needs ``perception.noisy.fit_axis_prob`` > 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from colibri_dock.planning import Command

KNOWN = ("overspeed", "jump", "stale", "deep", "noncompliant_ttl", "stall", "robot_fault", "link_loss", "limit",
         "tep_bias", "phantom", "axis_flip", "hub_scale", "fit_tilt")
WRONG_PERCEPTION = ("tep_bias", "phantom", "axis_flip", "hub_scale", "fit_tilt")


class FaultSpecError(ValueError):
    pass


@dataclass
class DockFaults:
    items: list[tuple[str, str | None, float]] = field(default_factory=list)

    @classmethod
    def parse(cls, spec: str | None) -> DockFaults:
        items = []
        for raw in (spec or "").split(","):
            raw = raw.strip()
            if not raw:
                continue
            name, at = raw, 0.0 if raw.split(":")[0] in WRONG_PERCEPTION else 1.0
            if "@" in raw:
                name, at_s = raw.split("@", 1)
                try:
                    at = float(at_s)
                except ValueError:
                    raise FaultSpecError(f"fault {raw!r}: time after '@' must be a number of seconds") from None
            arg = None
            if ":" in name:
                name, arg = name.split(":", 1)
            if name not in KNOWN:
                raise FaultSpecError(f"fault {raw!r}: unknown (known: {', '.join(KNOWN)})")
            if name in ("stall", "limit") and arg not in ("x", "y", "z", "a", "b"):
                raise FaultSpecError(f"fault {raw!r}: needs an axis, e.g. {name}:z")
            if name in ("deep", "tep_bias", "phantom", "hub_scale", "fit_tilt"):
                try:
                    float(arg)
                except (TypeError, ValueError):
                    example = {"deep": "deep:12", "hub_scale": "hub_scale:1.1", "fit_tilt": "fit_tilt:15"}.get(
                        name, f"{name}:3")
                    raise FaultSpecError(f"fault {raw!r}: needs a number, e.g. {example}") from None
            items.append((name, arg, at))
        return cls(items)

    @property
    def names(self) -> list[str]:
        return [n for n, _, _ in self.items]

    def _get(self, name: str):
        for n, arg, at in self.items:
            if n == name:
                return arg, at
        return None

    # -- robot-level faults
    def robot_faults(self):
        from colibri_dock.robot.faults import FaultConfig

        kw: dict = {}
        if (f := self._get("stall")) is not None:
            kw.update(stall_axis=f[0], stall_after_s=f[1])
        if (f := self._get("robot_fault")) is not None:
            kw.update(fault_at_s=f[1])
        if (f := self._get("link_loss")) is not None:
            kw.update(link_down_after_s=f[1])
        if (f := self._get("limit")) is not None:
            kw.update(limit_axis=f[0], limit_at_s=f[1])
        return FaultConfig(**kw)

    @property
    def robot_time_offset_faults(self) -> bool:
        return any(n in ("stall", "robot_fault", "link_loss", "limit") for n in self.names)

    # -- perception / planner faults
    @property
    def deep_insertion(self) -> bool:
        return self._get("deep") is not None

    @property
    def deep_insertion_mm(self) -> float:
        return float(self._get("deep")[0])

    def wrong_perception(self, seed: int, index: int):
        """The injected wrong-but-confident perception of trial ``index`` (None: none); the bias
        direction is drawn from ``(seed, index)``."""
        from colibri_dock.perception.oracle import WrongPerception

        found = [(n, arg, at) for n, arg, at in self.items if n in WRONG_PERCEPTION]
        if not found:
            return None
        direction = float(np.random.default_rng([int(seed), int(index), 11]).uniform(0, 2 * np.pi))
        w = WrongPerception(direction_rad=direction, start_s=min(at for _, _, at in found))
        for name, arg, _ in found:
            if name in ("tep_bias", "phantom"):
                w.tep_bias_mm, w.phantom = float(arg), name == "phantom"
            elif name == "axis_flip":
                w.axis_flip = True
            elif name == "fit_tilt":
                w.fit_tilt_deg = float(arg)
            else:
                w.hub_scale = float(arg)
        return w

    def perception_active(self, t: float) -> bool:
        f = self._get("stale")
        return f is None or t < f[1]

    def corrupt_estimate(self, est, t: float, now: float):
        return est

    def corrupt_command(self, cmd: Command, t: float, q: np.ndarray) -> Command:
        stale = self._get("stale")
        if cmd.kind == "velocity" and (stale is None or t < stale[1]):
            self._last_vel = cmd
        if (f := self._get("overspeed")) is not None and t >= f[1] and cmd.kind == "velocity":
            return Command("velocity", qdot=np.asarray(cmd.qdot) * 6.0 + np.array([0.5, 0, 0, 0, 0]),
                           perception_time=cmd.perception_time)
        if (f := self._get("jump")) is not None and f[1] <= t and not getattr(self, "_jumped", False):
            self._jumped = True
            return Command("move", q_target=np.asarray(q) + np.array([40.0, 0, 0, 0, 0]), v_max=4.0)
        if stale is not None and t >= stale[1]:
            last = getattr(self, "_last_vel", None)
            if last is not None:
                return last
        if (f := self._get("noncompliant_ttl")) is not None and t >= f[1] and cmd.kind == "velocity":
            cmd = Command("velocity", qdot=cmd.qdot, perception_time=cmd.perception_time, ttl_s=0.5)
        return cmd

    def reset(self) -> None:
        for attr in ("_jumped", "_last_vel"):
            if hasattr(self, attr):
                delattr(self, attr)
