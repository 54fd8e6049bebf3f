"""The ``Robot`` interface (LeRobot style: one small abstract class, one file per implementation).

Units at this interface: joints ``q = [x, y, z, a, b]`` in mm and rad (see
:mod:`colibri_core.kinematics`), velocities in mm/s and rad/s, times in seconds. The wire
protocol's integer units (nm, urad, ms) exist only inside the serial driver and the simulator.
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from colibri_core.kinematics import Kinematics


class RobotError(RuntimeError):
    """A robot command failed. ``code`` is the protocol's stable error code (or a driver-side
    one such as ``LINK`` for a lost link / ``TIMEOUT``)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True)
class RobotInfo:
    model: str
    firmware: str
    protocol: str


@dataclass
class RobotState:
    """A snapshot of the robot (``STAT?`` + ``POS?``)."""

    q: np.ndarray
    enabled: bool = False
    homed: bool = False
    moving: bool = False
    fault: bool = False
    estop: bool = False
    watchdog: bool = False
    limits: tuple[bool, bool, bool, bool, bool] = (False,) * 5
    timestamp: float = 0.0
    fault_reason: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def ok_to_move(self) -> bool:
        return self.enabled and self.homed and not (self.fault or self.estop or self.watchdog)


class Robot(ABC):
    """A 5-DoF micromanipulator. Implementations: ``SerialRobot`` (the driver) and
    ``SimRobot`` (in-process, for fast simulation). Both share :class:`Kinematics`."""

    kinematics: Kinematics

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def identify(self) -> RobotInfo: ...

    @abstractmethod
    def home(self, timeout_s: float = 30.0, should_stop=None) -> None:
        """Home all axes; blocks until homed (or raises). ``should_stop()`` true while homing:
        stop and raise ``RobotError("STOPPED")``."""

    @abstractmethod
    def enable(self, on: bool = True) -> None: ...

    @abstractmethod
    def state(self) -> RobotState: ...

    def pose(self) -> np.ndarray:
        """Joint position q (mm, rad)."""
        return self.state().q

    def tool_pose(self) -> np.ndarray:
        """``T_base_tool`` at the current joints."""
        return self.kinematics.forward(self.pose())

    @abstractmethod
    def move_to(self, q: np.ndarray, v_max: float | None = None) -> None:
        """Absolute move (``MOVA``); returns once accepted, see ``state().moving``."""

    @abstractmethod
    def velocity(self, qdot: np.ndarray, ttl_s: float) -> None:
        """Joint velocity command (``VEL``) that expires after ``ttl_s`` (<= 0.1 s)."""

    @abstractmethod
    def stop(self) -> None:
        """Controlled stop (decelerate to rest)."""

    @abstractmethod
    def estop(self) -> None:
        """Emergency stop, latched until ``clear`` + ``home``."""

    @abstractmethod
    def clear(self) -> None:
        """Clear a latched fault / e-stop; homing is required afterwards."""

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        with contextlib.suppress(Exception):  # a failing stop on close must not mask the cause
            self.stop()
        self.close()
