"""What the trocar and the tool project to in the camera: the hub's top rim (points, ellipse,
apparent size), the depth a hub size implies, and the tip pixel a hand-eye transform predicts.

Pure projections with :class:`~colibri_core.camera.CameraModel`; the hub fit
(:mod:`colibri_dock.perception.hub_fit`), the trocar-model fit, the oracle, the tip detector, the
planning intake and the live view use them.
"""

from __future__ import annotations

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.rotations import perpendicular_basis
from colibri_core.transforms import invert_T


def _perp_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(axis, float)
    return perpendicular_basis(a / np.linalg.norm(a))


_RIM_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def hub_rim_points(tep_cam: np.ndarray, axis_cam: np.ndarray, hub_diameter_mm: float, n: int = 24) -> np.ndarray:
    """Points (n, 3) of the hub's top rim (a circle around the TEP, normal = the axis)."""
    if n not in _RIM_CACHE:
        ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        _RIM_CACHE[n] = (np.cos(ang)[:, None], np.sin(ang)[:, None])
    c, s = _RIM_CACHE[n]
    e1, e2 = _perp_basis(axis_cam)
    r = 0.5 * hub_diameter_mm
    return np.asarray(tep_cam, float)[None] + r * (c * e1[None] + s * e2[None])


def hub_ellipse(camera: CameraModel, tep_cam: np.ndarray, axis_cam: np.ndarray, hub_diameter_mm: float):
    """The projected hub rim as ``((u, v), (major_px, minor_px), angle_deg)`` (``cv2.fitEllipse``)."""
    import cv2

    uv = camera.project(hub_rim_points(tep_cam, axis_cam, hub_diameter_mm)).astype(np.float32)
    (cu, cv_), (a, b), ang = cv2.fitEllipse(uv)
    return (cu, cv_), (max(a, b), min(a, b)), ang


def hub_major_px(camera: CameraModel, tep_cam: np.ndarray, axis_cam: np.ndarray, hub_diameter_mm: float) -> float:
    """Apparent hub diameter in pixels: the major axis of the projected rim ellipse."""
    return float(hub_ellipse(camera, tep_cam, axis_cam, hub_diameter_mm)[1][0])


def hub_depth(camera: CameraModel, tep_px: np.ndarray, axis_cam: np.ndarray, major_px: float,
              hub_diameter_mm: float, iterations: int = 3) -> float:
    """Distance (mm) from the camera centre to the TEP along its ray, from the hub's apparent
    major axis. Starts from ``f D / major`` and rescales by exact projections (the ratio is
    almost exactly inverse-proportional, so 2-3 iterations reach < 0.01 %)."""
    ray = camera.unproject(np.asarray(tep_px, float)[None])[0]
    f = 0.5 * (camera.fx + camera.fy)
    rho = f * hub_diameter_mm / max(float(major_px), 1e-6)
    for _ in range(iterations):
        pred = hub_major_px(camera, ray * rho, axis_cam, hub_diameter_mm)
        rho *= pred / float(major_px)
    return float(rho)


def calibrated_tip_px(camera: CameraModel, T_tool_cam: np.ndarray) -> np.ndarray:
    """The tip pixel that ``T_tool_cam`` predicts (the tool origin projected, distortion included)."""
    tip_cam = invert_T(np.asarray(T_tool_cam, float))[:3, 3]
    return camera.project(tip_cam[None])[0]
