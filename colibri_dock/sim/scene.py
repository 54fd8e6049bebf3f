"""A simulated scene attached to a live robot (``colibri-dock run --camera sim[:SEED[:INDEX]]``):
the trial's eye and trocar, seen from wherever the robot's camera is, as truth for the oracle /
noisy perception or as rendered frames for the learned one."""

from __future__ import annotations

import numpy as np

from colibri_core.transforms import invert_T
from colibri_dock.perception.base import FrameTruth
from colibri_dock.sim.world import TrialSpec


class SimScene:
    def __init__(self, spec: TrialSpec, kinematics, render_camera=None, t0: float = 0.0) -> None:
        self.spec = spec
        self.kin = kinematics
        self.render_camera = render_camera
        self.t0 = t0
        self._index = 0

    def T_cam_trocar(self, q: np.ndarray, now: float) -> np.ndarray:
        T_base_cam = self.kin.forward(q) @ self.spec.T_tool_cam_true
        return invert_T(T_base_cam) @ self.spec.T_base_trocar(now - self.t0)

    def truth(self, q: np.ndarray, now: float) -> FrameTruth:
        self._index += 1
        return FrameTruth(now, self.T_cam_trocar(q, now), frame_index=self._index - 1,
                          T_cam_tool=invert_T(self.spec.T_tool_cam_true))

    def frame(self, q: np.ndarray, now: float):
        if self.render_camera is None:
            raise RuntimeError("this scene has no render camera (use oracle or noisy perception)")
        self._index += 1
        return self.render_camera.render_frame(self.T_cam_trocar(q, now), self.spec, now - self.t0,
                                               T_cam_tool=invert_T(self.spec.T_tool_cam_true), timestamp=now,
                                               index=self._index - 1)

    def truth_record(self, q: np.ndarray, now: float) -> dict:
        T_bt = self.spec.T_base_trocar(now - self.t0)
        tip = self.kin.forward(q)[:3, 3]
        return {"tep_base": [float(x) for x in T_bt[:3, 3]], "axis_base": [float(x) for x in T_bt[:3, 2]],
                "tip_trocar": [float(x) for x in (invert_T(T_bt) @ np.append(tip, 1.0))[:3]]}
