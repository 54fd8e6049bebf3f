"""What the operator view draws on a camera frame, in pixels, and the drawing itself.

:func:`overlay_geometry` turns what the planner believes (TEP estimate and covariance, axis,
hand-eye) and what the perception saw (TEP, tip) into pixels of the current camera view;
:func:`annotate` draws them with :mod:`colibri_core.overlay` plus a status header.
:func:`schematic_frame` draws a stand-in camera image from the simulator's truth when there is
no camera image (oracle / noisy perception): the hub, its lumen and the instrument, labelled as
drawn. The live view (server thread) and the replay video use the same three functions.
"""

from __future__ import annotations

import numpy as np

from colibri_core import overlay
from colibri_core.camera import CameraModel, rescale_px
from colibri_core.transforms import invert_T

AXIS_LENGTH_MM = 3.0
BANNER_RGB = {"ENABLED": (30, 150, 60), "DISABLED": (90, 90, 90), "FAULT": (200, 30, 30)}


def _px(a) -> list[float] | None:
    return None if a is None else [float(x) for x in np.asarray(a, float).reshape(-1)[:2]]


def project_point_cov(camera: CameraModel, p_cam: np.ndarray, cov_cam: np.ndarray) -> np.ndarray:
    """The 2x2 pixel covariance of a camera-frame point with 3x3 covariance ``cov_cam`` (pinhole
    Jacobian at ``p_cam``; the lens distortion's effect on the spread is left out)."""
    x, y, z = (float(v) for v in p_cam)
    J = np.array([[camera.fx / z, 0.0, -camera.fx * x / z ** 2],
                  [0.0, camera.fy / z, -camera.fy * y / z ** 2]])
    return J @ np.asarray(cov_cam, float) @ J.T


def overlay_geometry(camera: CameraModel, T_base_cam: np.ndarray | None, estimate: dict | None = None,
                     tep_base=None, tep_cov=None, axis_base=None, tip_predicted_px=None) -> dict:
    """Pixels of the view's markers (JSON-ready; None where unknown or behind the camera):
    ``tep_seen_px`` / ``tip_seen_px`` (this frame's perception), ``tep_target_px`` (the planner's
    3-D TEP in the current view: the camera-TEP ray target), ``tep_cov_px`` (its 2x2
    covariance), ``axis_px`` (the planner's trocar axis from the target, ``AXIS_LENGTH_MM``)
    and ``tip_predicted_px`` (where the hand-eye in use puts the tip)."""
    est = estimate or {}
    geo: dict = {"width": camera.width, "height": camera.height,
                 "tep_seen_px": _px(est.get("tep_px")) if est.get("found") else None,
                 "tip_seen_px": _px(est.get("tip_px")), "tip_predicted_px": _px(tip_predicted_px),
                 "tep_target_px": None, "tep_cov_px": None, "axis_px": None}
    if T_base_cam is None or tep_base is None:
        return geo
    T_cam_base = invert_T(np.asarray(T_base_cam, float))
    p_cam = T_cam_base[:3, :3] @ np.asarray(tep_base, float) + T_cam_base[:3, 3]
    if p_cam[2] <= 1.0:
        return geo
    geo["tep_target_px"] = _px(camera.project(p_cam[None])[0])
    if tep_cov is not None:
        cov_cam = T_cam_base[:3, :3] @ np.asarray(tep_cov, float) @ T_cam_base[:3, :3].T
        geo["tep_cov_px"] = project_point_cov(camera, p_cam, cov_cam).tolist()
    if axis_base is not None:
        axis_cam = T_cam_base[:3, :3] @ np.asarray(axis_base, float)
        uv = overlay.axis_polyline(camera, overlay.axis_pose(p_cam, axis_cam), AXIS_LENGTH_MM)
        geo["axis_px"] = None if uv is None else uv.tolist()
    return geo


def annotate(rgb: np.ndarray, geometry: dict, header: list[str] | None = None, banner: str | None = None,
             copy: bool = True) -> np.ndarray:
    """``rgb`` (a copy, or itself with ``copy=False``) with the markers of ``geometry`` (scaled
    when the image is not the camera's size) and, optionally, a banner (ENABLED / DISABLED /
    FAULT) and header lines."""
    img = np.ascontiguousarray(np.array(rgb, dtype=np.uint8, copy=True)) if copy else rgb
    sx = img.shape[1] / float(geometry.get("width") or img.shape[1])
    sy = img.shape[0] / float(geometry.get("height") or img.shape[0])

    def sc(p):
        return None if p is None else rescale_px(p, (sx, sy)).tolist()

    r = max(6.0, img.shape[0] / 40)
    axis = geometry.get("axis_px")
    overlay.draw_axis(img, None if axis is None else np.array([sc(p) for p in axis]))
    target, cov = sc(geometry.get("tep_target_px")), geometry.get("tep_cov_px")
    if cov is not None:
        cov = np.diag([sx, sy]) @ np.asarray(cov, float) @ np.diag([sx, sy])
    tip_pred = sc(geometry.get("tip_predicted_px"))
    overlay.draw_link(img, tip_pred, target, overlay.TIP_PREDICTED, thickness=1)
    overlay.draw_tip(img, tip_pred, overlay.TIP_PREDICTED, predicted=True, radius=r)
    overlay.draw_tip(img, sc(geometry.get("tip_seen_px")), overlay.TIP_SEEN, radius=0.6 * r)
    overlay.draw_tep(img, target, overlay.TEP_ESTIMATE, radius=1.6 * r, cov_px=cov)  # the crosses on top
    overlay.draw_tep(img, sc(geometry.get("tep_seen_px")), overlay.TEP_SEEN, radius=r)
    scale = max(0.4, img.shape[0] / 900)
    y = 2
    if banner is not None:
        y = overlay.draw_text(img, f" {banner} ", (2, y), scale=1.4 * scale, thickness=2,
                              background=BANNER_RGB.get(banner, (90, 90, 90)))
    for line in header or []:
        y = overlay.draw_text(img, line, (2, y), scale=scale)
    return img


_BACKGROUND: dict[tuple[int, int], np.ndarray] = {}


def _background(width: int, height: int) -> np.ndarray:
    """A dim, vignetted, sclera-coloured background (cached per size)."""
    key = (width, height)
    if key not in _BACKGROUND:
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        r2 = ((xx - width / 2) / width) ** 2 + ((yy - height / 2) / height) ** 2
        shade = np.clip(1.0 - 1.2 * r2, 0.3, 1.0)[..., None]
        _BACKGROUND[key] = (np.array([150, 110, 100], np.float32) * shade).astype(np.uint8)
    return _BACKGROUND[key]


def schematic_frame(camera: CameraModel, T_cam_trocar: np.ndarray | None, T_cam_tool: np.ndarray | None,
                    hub_diameter_mm: float = 2.0, lumen_diameter_mm: float = 0.65,
                    shaft_diameter_mm: float = 0.6) -> np.ndarray:
    """A drawn stand-in for the camera image (RGB): the trocar hub and its lumen where the truth
    puts them, the instrument shaft from its tip back, and a 'DRAWN' label."""
    import cv2

    from colibri_dock.perception.geometry import hub_rim_points

    img = _background(camera.width, camera.height).copy()
    sh = overlay.SHIFT

    def poly(points_cam: np.ndarray) -> np.ndarray | None:
        if np.any(points_cam[:, 2] <= 1.0):
            return None
        return np.rint(camera.project(points_cam) * (1 << sh)).astype(np.int32)

    if T_cam_trocar is not None:
        T = np.asarray(T_cam_trocar, float)
        tep, axis = T[:3, 3], T[:3, 2]
        for diameter, colour in ((hub_diameter_mm * 1.3, (120, 120, 125)), (hub_diameter_mm, (205, 205, 210)),
                                 (lumen_diameter_mm, (25, 20, 25))):
            pts = poly(hub_rim_points(tep, axis, diameter, n=48))
            if pts is not None:
                cv2.fillPoly(img, [pts], colour, cv2.LINE_AA, sh)
    if T_cam_tool is not None:
        T = np.asarray(T_cam_tool, float)
        seg = T[:3, 3][None] - np.linspace(0.0, 15.0, 2)[:, None] * T[:3, 2][None]
        if np.all(seg[:, 2] > 1.0):
            uv = camera.project(seg)
            width_px = max(2, int(camera.fx * shaft_diameter_mm / max(seg[0, 2], 1.0)))
            cv2.line(img, tuple(int(v) for v in np.rint(uv[0] * (1 << sh))),
                     tuple(int(v) for v in np.rint(uv[1] * (1 << sh))), (70, 75, 85), width_px, cv2.LINE_AA, sh)
    overlay.draw_text(img, "DRAWN FROM THE SIMULATION (no camera image)", (2, camera.height - 20),
                      scale=max(0.35, camera.height / 1200), colour=(220, 220, 220), background=(40, 40, 40))
    return img


def world_pose(kinematics, q: np.ndarray, T_base_trocar: np.ndarray, T_tool_cam_true: np.ndarray):
    """``(T_cam_trocar, T_cam_tool)`` of the simulated world at joints ``q``."""
    T_base_cam = kinematics.forward(np.asarray(q, float)) @ np.asarray(T_tool_cam_true, float)
    T_cam_base = invert_T(T_base_cam)
    return T_cam_base @ np.asarray(T_base_trocar, float), invert_T(np.asarray(T_tool_cam_true, float))
