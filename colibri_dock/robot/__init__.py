"""Robots behind one interface: the serial driver and the in-process simulated robot."""

from colibri_dock.robot.base import Robot, RobotError, RobotInfo, RobotState

__all__ = ["Robot", "RobotError", "RobotInfo", "RobotState"]
