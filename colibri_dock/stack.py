"""The docking stack's parts, built the same way for the rig (``run``), the simulation (``sim``)
and the tools: :func:`load_setup` reads what the config's files say about the rig (camera model,
hand-eye, trocar / eye geometry, robot), :func:`make_planner` builds the planner inside the safety
layer's limits. The loop that runs them is :class:`colibri_dock.loop.DockingLoop`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel, CameraOptics
from colibri_core.kinematics import Kinematics
from colibri_core.schemas import RobotConfig, TrocarEyeConfig, TrocarGeometry
from colibri_dock.config import DockConfig


@dataclass(frozen=True)
class DockSetup:
    """The rig as the config's files describe it (``camera_file`` / ``hand_eye_file``: where from)."""

    camera: CameraModel
    geometry: TrocarEyeConfig
    robot: RobotConfig
    T_tool_cam: np.ndarray
    camera_file: Path
    hand_eye_file: Path


@dataclass
class DockStack:
    """The parts a docking cycle runs through: perception -> planner -> safety layer -> robot, and
    the camera that gives the frames (None: a simulated scene gives them)."""

    robot: object
    safety: object
    planner: object
    perception: object
    camera: object | None = None


def load_setup(config: DockConfig, camera_file: Path | None = None, hand_eye_file: Path | None = None) -> DockSetup:
    """Camera intrinsics, trocar / eye geometry, robot config and the calibrated hand-eye from the
    config's ``files`` (None: the bundled defaults), ``camera_file`` / ``hand_eye_file`` overriding
    them (the rig's ``--calib`` / ``--hand-eye``). Raises what the readers raise on a bad file."""
    from colibri_core.config import default_config_path
    from colibri_core.schemas import load_robot_config, load_trocar_config
    from colibri_core.transforms import load_transform_yaml

    f = config.files
    camera_file = Path(camera_file or f.camera or default_config_path("camera.yaml"))
    hand_eye_file = Path(hand_eye_file or f.hand_eye or default_config_path("hand_eye.yaml"))
    camera = CameraModel.from_yaml(camera_file)
    T_tool_cam = load_transform_yaml(hand_eye_file)
    return DockSetup(camera=camera, geometry=load_trocar_config(f.trocar), robot=load_robot_config(f.robot),
                     T_tool_cam=T_tool_cam, camera_file=camera_file, hand_eye_file=hand_eye_file)


def make_planner(config: DockConfig, kinematics: Kinematics, camera: CameraModel, T_tool_cam: np.ndarray,
                 trocar: TrocarGeometry, safety, optics: CameraOptics | None = None, perception: str = ""):
    """The staged planner with the calibrated hand-eye, its motion inside what ``safety`` accepts
    (:meth:`~colibri_dock.planning.limits.PlannerLimits.from_safety`); ``optics``: the lens the
    frames come through (its depth of field), None when unknown or the frames are sharp;
    ``perception``: the kind it plans from (whether it fits the trocar model: the gate's fit check)."""
    from colibri_dock.perception import fits_trocar
    from colibri_dock.planning import PlannerLimits, StagedPlanner

    limits = PlannerLimits.from_safety(safety, kinematics, config.control.velocity_ttl_s, config.planner)
    return StagedPlanner(config, kinematics, camera, T_tool_cam, trocar, limits, optics=optics,
                         fits_trocar=fits_trocar(perception, config.perception))
