"""Alias of :mod:`colibri_dock.robot.sim_server` (``start_sim_robot``, ``SimRobotHandle``)."""

from colibri_dock.robot.sim_server import SimRobotHandle, SimRobotServer, start_sim_robot

__all__ = ["SimRobotHandle", "SimRobotServer", "start_sim_robot"]
