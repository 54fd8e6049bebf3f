"""Eye geometry shared by the generator and the docking simulation.

Eye frame: origin at the globe centre, +Z through the corneal apex (anterior). The limbus is
the circle where the cornea meets the sclera. A trocar sits on the sclera a given arc length
posterior to the limbus, at a meridian angle about +Z.
"""

from __future__ import annotations

import numpy as np

from colibri_core.rotations import rotation_from_axis
from colibri_core.schemas import EyeGeometry, TrocarGeometry
from colibri_core.transforms import make_T


def limbus_polar_angle(eye: EyeGeometry) -> float:
    """Polar angle (from +Z) of the limbus on the globe."""
    return float(np.arcsin(min(1.0, eye.limbus_radius_mm / eye.globe_radius_mm)))


def scleral_point(eye: EyeGeometry, meridian: float, posterior_mm: float | None = None):
    """Point on the globe and its outward normal, ``posterior_mm`` of arc behind the limbus."""
    s = eye.trocar_posterior_to_limbus_mm if posterior_mm is None else posterior_mm
    theta = limbus_polar_angle(eye) + s / eye.globe_radius_mm
    n = np.array([np.sin(theta) * np.cos(meridian), np.sin(theta) * np.sin(meridian), np.cos(theta)])
    return eye.globe_radius_mm * n, n


def T_eye_trocar(eye: EyeGeometry, trocar: TrocarGeometry, meridian: float,
                 axis_tilt: float = 0.0, tilt_direction: float = 0.0, roll: float = 0.0,
                 posterior_mm: float | None = None) -> np.ndarray:
    """Trocar frame in the eye frame: origin at the TEP, +Z the trocar axis (out of the eye).

    The axis is the outward normal tilted by ``axis_tilt`` towards ``tilt_direction`` (an angle
    about the normal). The collar sits on the sclera at the insertion point; the TEP is
    ``height_above_sclera_mm`` along the axis from there.
    """
    p, n = scleral_point(eye, meridian, posterior_mm)
    R_n = rotation_from_axis(n)
    tilt_axis = R_n @ np.array([np.cos(tilt_direction), np.sin(tilt_direction), 0.0])
    from scipy.spatial.transform import Rotation

    axis = Rotation.from_rotvec(tilt_axis * axis_tilt).apply(n)
    R = rotation_from_axis(axis, roll)
    tep = p + axis * trocar.height_above_sclera_mm
    return make_T(R, tep)
