"""Fault injection for the simulated robot: a lossy link and device faults.

The same :class:`FaultConfig` drives the in-process :class:`~colibri_dock.robot.sim_robot.SimRobot`
and the ``colibri-dock sim-robot`` process (flags ``--drop``, ``--corrupt``, ``--delay-ms``,
``--stall-axis``, ...). Times (``*_at_s``, ``*_after_s``) are seconds after the simulated
device was created, on its clock.
"""

from __future__ import annotations

import random
from typing import Literal

from pydantic import Field

from colibri_core.config import StrictModel

AxisName = Literal["x", "y", "z", "a", "b"]
AXIS_INDEX = {"x": 0, "y": 1, "z": 2, "a": 3, "b": 4}


class FaultConfig(StrictModel):
    """What goes wrong. All defaults: nothing.

    Link (each direction independently): ``drop_p`` loses a frame, ``corrupt_p`` changes one
    byte of it (the CRC then drops it), ``delay_ms`` delays each reply by a uniform 0..delay_ms
    (replies later than the host's timeout arrive stale and are discarded by SEQ);
    ``link_down_after_s`` loses every frame from then on (link loss), for ``link_down_for_s``
    seconds when that is set (a glitch: the link comes back).
    Device: ``stall_axis`` stops moving from ``stall_after_s`` on (the controller detects the
    following error and latches ``STALL_<AXIS>``); ``fault_at_s`` latches an ``INJECTED``
    fault; ``limit_axis`` trips that axis' limit switch at ``limit_at_s`` (``LIMIT_<AXIS>``);
    ``fail_verbs`` answer ``ERR fail_code`` with probability ``fail_p`` instead of executing.
    """

    drop_p: float = Field(0.0, ge=0.0, le=1.0)
    corrupt_p: float = Field(0.0, ge=0.0, le=1.0)
    delay_ms: float = Field(0.0, ge=0.0, le=10000.0)
    link_down_after_s: float | None = Field(None, ge=0.0)
    link_down_for_s: float | None = Field(None, gt=0.0)
    stall_axis: AxisName | None = None
    stall_after_s: float = Field(0.0, ge=0.0)
    fault_at_s: float | None = Field(None, ge=0.0)
    limit_axis: AxisName | None = None
    limit_at_s: float = Field(0.0, ge=0.0)
    fail_verbs: list[str] = []
    fail_p: float = Field(1.0, ge=0.0, le=1.0)
    fail_code: str = "BUSY"
    seed: int = 0

    @property
    def link_faults(self) -> bool:
        return self.drop_p > 0 or self.corrupt_p > 0 or self.delay_ms > 0 or self.link_down_after_s is not None


class LossyChannel:
    """Applies a :class:`FaultConfig`'s link faults to frames (both directions)."""

    def __init__(self, faults: FaultConfig | None = None, t0: float = 0.0) -> None:
        self.faults = faults or FaultConfig()
        self.rng = random.Random(self.faults.seed)
        self.t0 = t0
        self.dropped = 0
        self.corrupted = 0

    def _down(self, t: float) -> bool:
        f, d = self.faults.link_down_after_s, self.faults.link_down_for_s
        return f is not None and t - self.t0 >= f and (d is None or t - self.t0 < f + d)

    def _mangle(self, data: bytes, t: float) -> bytes | None:
        if self._down(t):
            self.dropped += 1
            return None
        f = self.faults
        if f.drop_p > 0 and self.rng.random() < f.drop_p:
            self.dropped += 1
            return None
        if f.corrupt_p > 0 and self.rng.random() < f.corrupt_p and data:
            b = bytearray(data)
            i = self.rng.randrange(len(b))
            b[i] = (b[i] + self.rng.randrange(1, 256)) % 256  # always a different byte
            self.corrupted += 1
            return bytes(b)
        return data

    def to_device(self, data: bytes, t: float) -> bytes | None:
        """A request on its way to the device (``None``: lost)."""
        return self._mangle(data, t)

    def to_host(self, data: bytes, t: float) -> tuple[bytes | None, float]:
        """A reply on its way back: (bytes or ``None`` if lost, delay in seconds)."""
        out = self._mangle(data, t)
        delay = self.rng.uniform(0.0, self.faults.delay_ms) / 1000.0 if self.faults.delay_ms > 0 else 0.0
        return out, delay
