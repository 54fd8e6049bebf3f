"""The planner's unit loop for the planning tests: an ideal robot (an integrator of the commanded
joint velocities, no safety layer), the oracle perception and the staged planner, stepped at the
control rate; the rig's camera, trocar, kinematics and hand-eye."""

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.kinematics import Kinematics
from colibri_core.schemas import load_trocar_config
from colibri_core.transforms import invert_T, load_transform_yaml, make_T
from colibri_dock.config import DockConfig
from colibri_dock.perception.base import FrameTruth
from colibri_dock.perception.oracle import OraclePerception
from colibri_dock.planning import StagedPlanner

CAM = CameraModel.from_yaml(default_config_path("camera.yaml"))
GEO = load_trocar_config()
KIN = Kinematics()
T_TOOL_CAM = load_transform_yaml(default_config_path("hand_eye.yaml"))


def world(axis_off_deg=10.0, dist=10.0):
    """A trocar at (1, -1, 10) with axis ~ -Z; the tool 'dist' mm back, axis tilted."""
    axis = np.array([0.1, -0.05, -1.0])
    axis /= np.linalg.norm(axis)
    T_bt = make_T(np.eye(3), [1.0, -1.0, 10.0])
    from colibri_core.rotations import rotation_from_axis

    T_bt[:3, :3] = rotation_from_axis(axis)
    tip = T_bt[:3, 3] + axis * dist + np.array([0.8, 0.5, 0.0])
    from scipy.spatial.transform import Rotation

    d = Rotation.from_rotvec(np.array([1.0, 0.0, 0.0]) * np.deg2rad(axis_off_deg)).apply(-axis)
    T = make_T(np.eye(3), tip)
    T[:3, 2] = d
    return T_bt, KIN.inverse(T)


class Loop:
    """Ideal robot + oracle perception + planner, stepped at the control rate."""

    def __init__(self, cfg=None, axis_off_deg=10.0, T_calib=None):
        self.cfg = cfg or DockConfig()
        self.T_bt, self.q = world(axis_off_deg)
        self.planner = StagedPlanner(self.cfg, KIN, CAM, T_TOOL_CAM if T_calib is None else T_calib, GEO.trocar)
        self.oracle = OraclePerception(CAM, GEO.trocar)
        self.dt = 1.0 / self.cfg.control.rate_hz
        self.t = 0.0
        self.move_target = None
        self.transitions = [self.planner.stage]
        self.hidden = False
        self.frozen = False

    def step(self):
        T_cam = KIN.forward(self.q) @ T_TOOL_CAM
        est = None
        if not self.hidden:
            est = self.oracle.process(truth=FrameTruth(self.t, invert_T(T_cam) @ self.T_bt,
                                                       T_cam_tool=invert_T(T_TOOL_CAM)))
        st = self.planner.step(self.t, self.q, est)
        cmd = st.command
        if not self.frozen:
            if cmd.kind == "velocity":
                self.move_target = None
                self.q = self.q + np.asarray(cmd.qdot) * self.dt
            elif cmd.kind == "move":
                self.move_target = np.asarray(cmd.q_target)
            elif cmd.kind == "stop":
                self.move_target = None
            if self.move_target is not None:
                dq = self.move_target - self.q
                step = np.clip(dq, -KIN.v_max * self.dt, KIN.v_max * self.dt)
                self.q = self.q + step
        self.t += self.dt
        if self.planner.stage != self.transitions[-1]:
            self.transitions.append(self.planner.stage)
        return st

    def run_until(self, stage=None, max_s=30.0, predicate=None):
        t_end = self.t + max_s
        while self.t < t_end:
            st = self.step()
            if stage is not None and self.planner.stage == stage:
                return st
            if predicate is not None and predicate(st):
                return st
            if st.finished:
                return st
        return None

    def tip_and_axis(self):
        T = KIN.forward(self.q)
        return T[:3, 3], T[:3, 2]
