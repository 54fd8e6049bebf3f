"""Robots behind one interface: the serial driver and the in-process simulated robot.

Imported lazily, so the link process (``colibri_dock.robot.link_proxy``) starts light."""

_WHERE = {"Robot": "base", "RobotError": "base", "RobotInfo": "base", "RobotState": "base",
          "FaultConfig": "faults", "SimRobot": "sim_robot", "SerialRobot": "serial_robot",
          "start_sim_robot": "sim_server"}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(name)
    import importlib

    return getattr(importlib.import_module(f"colibri_dock.robot.{_WHERE[name]}"), name)
