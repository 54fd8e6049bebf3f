"""The one kinematic model of the 5-DoF micromanipulator (sim robot, driver, planner, calibration).

Joint vector ``q = [x, y, z, a, b]`` (mm, mm, mm, rad, rad)::

    T_base_tool(q) = Trans(x, y, 0) @ Rx(a) @ Ry(b) @ Trans(0, 0, z) @ Trans(tip_offset)

The parallel stages translate (x, y) and tilt (a about base X, then b about the tilted Y)
the decoupled prismatic stage, which moves the tool along its own +Z (the insertion axis;
at zero tilt, base +Z). The tool frame's origin is the instrument tip, +Z its forward axis.
"""

from __future__ import annotations

import numpy as np

from colibri_core.schemas import RobotConfig
from colibri_core.transforms import make_T, rot_x, rot_y

AXES = ("x", "y", "z", "a", "b")


class Kinematics:
    def __init__(self, config: RobotConfig | None = None) -> None:
        self.config = config or RobotConfig()
        self.tip_offset = np.asarray(self.config.tool_tip_offset_mm, dtype=float)
        self.q_min, self.q_max = self.config.limits.as_arrays()
        tv, rv = self.config.max_velocity.translation, self.config.max_velocity.tilt
        ta, ra = self.config.max_acceleration.translation, self.config.max_acceleration.tilt
        self.v_max = np.array([tv, tv, tv, rv, rv])
        self.a_max = np.array([ta, ta, ta, ra, ra])
        self.resolution = np.array([self.config.encoder_resolution_nm * 1e-6] * 3
                                   + [self.config.encoder_resolution_urad * 1e-6] * 2)

    @staticmethod
    def rotation(a: float, b: float) -> np.ndarray:
        return rot_x(a) @ rot_y(b)

    def forward(self, q: np.ndarray) -> np.ndarray:
        """``T_base_tool`` for joints q."""
        x, y, z, a, b = np.asarray(q, dtype=float).reshape(5)
        R = self.rotation(a, b)
        p = np.array([x, y, 0.0]) + R @ (np.array([0.0, 0.0, z]) + self.tip_offset)
        return make_T(R, p)

    def inverse(self, T_base_tool: np.ndarray) -> np.ndarray:
        """Joints reaching ``T_base_tool``'s tip position and +Z direction (the tool's roll
        about its axis is not a DoF of this robot and is ignored)."""
        T = np.asarray(T_base_tool, dtype=float)
        d = T[:3, 2] / np.linalg.norm(T[:3, 2])
        # d = Rx(a) Ry(b) e_z = [sin b, -sin a cos b, cos a cos b]
        b = np.arcsin(np.clip(d[0], -1.0, 1.0))
        a = np.arctan2(-d[1], d[2])
        R = self.rotation(a, b)
        # p = [x, y, 0] + R (z e_z + o)  ->  solve for x, y, z
        rhs = T[:3, 3] - R @ self.tip_offset
        z = rhs[2] / R[2, 2]
        xy = rhs[:2] - R[:2, 2] * z
        return np.array([xy[0], xy[1], z, a, b])

    def direction(self, a: float, b: float) -> np.ndarray:
        """Tool +Z in the base frame for tilts a, b."""
        return self.rotation(a, b)[:, 2]

    def within_limits(self, q: np.ndarray, margin: np.ndarray | float = 0.0) -> np.ndarray:
        """Per-axis bool: q inside [q_min + margin, q_max - margin]."""
        q = np.asarray(q, dtype=float).reshape(5)
        return (q >= self.q_min + margin) & (q <= self.q_max - margin)

    def quantize(self, q: np.ndarray) -> np.ndarray:
        """Joint values as the encoders would read them."""
        return np.round(np.asarray(q, float) / self.resolution) * self.resolution

    def min_time(self, q_from: np.ndarray, q_to: np.ndarray) -> float:
        """Time-optimal duration of a synchronised point-to-point move (trapezoidal per axis)."""
        dq = np.abs(np.asarray(q_to, float) - np.asarray(q_from, float))
        t = np.zeros(5)
        for i in range(5):
            v, a, d = self.v_max[i], self.a_max[i], dq[i]
            if d <= v * v / a:
                t[i] = 2.0 * np.sqrt(d / a)
            else:
                t[i] = d / v + v / a
        return float(t.max())
