"""Robots behind one interface: the serial driver and the in-process simulated robot."""

from colibri_dock.robot.base import Robot, RobotError, RobotInfo, RobotState
from colibri_dock.robot.faults import FaultConfig
from colibri_dock.robot.sim_robot import SimRobot

__all__ = ["FaultConfig", "Robot", "RobotError", "RobotInfo", "RobotState", "SerialRobot", "SimRobot",
           "start_sim_robot"]


def __getattr__(name: str):
    # pyserial is imported only when the serial side is used
    if name == "SerialRobot":
        from colibri_dock.robot.serial_robot import SerialRobot

        return SerialRobot
    if name == "start_sim_robot":
        from colibri_dock.robot.sim_server import start_sim_robot

        return start_sim_robot
    raise AttributeError(name)
