"""Clocks: wall time for the rig and the serial simulator, simulated time for fast simulations.

Everything time-dependent in the runtime (robot model, watchdogs, perception staleness,
planner timeouts) reads a :class:`Clock`, so hundreds of simulated trials run faster than
real time with the same code that runs the rig.
"""

from __future__ import annotations

import time


class Clock:
    """Monotonic seconds."""

    def now(self) -> float:
        raise NotImplementedError

    def sleep(self, dt: float) -> None:
        raise NotImplementedError


class WallClock(Clock):
    def now(self) -> float:
        return time.monotonic()

    def sleep(self, dt: float) -> None:
        if dt > 0:
            time.sleep(dt)


class SimClock(Clock):
    """Simulated time; ``sleep`` and ``advance`` move it forward instantly."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> None:
        if dt < 0:
            raise ValueError("time cannot go backwards")
        self._t += dt

    def sleep(self, dt: float) -> None:
        self.advance(max(0.0, dt))
