"""The one place that draws a TEP, a trocar axis and an instrument tip on an image.

numpy + OpenCV only. Images are RGB ``uint8`` (the project's convention; convert to BGR only
to encode). Pixels follow the OpenCV convention (CONVENTIONS.md); drawing is sub-pixel
(fixed-point ``shift``), so a marker sits where its float pixel says. Used by
``colibri-gen preview`` (contact sheet), ``colibri-train eval`` (example frames), the live
operator view and the annotated replay video of ``colibri-dock``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

SHIFT = 4
_SCALE = 1 << SHIFT

# RGB
TEP_SEEN = (0, 255, 0)          # the detector's TEP (label: visible)
TEP_HIDDEN = (255, 40, 40)      # a label's TEP that is not visible
TEP_ESTIMATE = (0, 200, 255)    # the planner's TEP (3-D estimate projected) = the camera-TEP ray target
AXIS = (255, 220, 0)            # trocar axis
TIP_SEEN = (255, 0, 255)        # the instrument tip found in the image
TIP_PREDICTED = (255, 255, 255)  # where the hand-eye calibration puts the tip
GROUND_TRUTH = (0, 255, 0)
PREDICTION = (255, 60, 60)


def _fx(p: Sequence[float]) -> tuple[int, int]:
    """A float pixel as OpenCV fixed-point coordinates."""
    return int(round(float(p[0]) * _SCALE)), int(round(float(p[1]) * _SCALE))


def _thick(img: np.ndarray, thickness: int | None) -> int:
    """Line thickness that stays visible on large frames (1 px per 480 px of height)."""
    return thickness if thickness is not None else max(1, int(round(img.shape[0] / 480)))


def _finite(p) -> bool:
    return p is not None and bool(np.all(np.isfinite(np.asarray(p, float))))


def draw_cross(img: np.ndarray, px, colour, radius: float = 6.0, thickness: int | None = None) -> np.ndarray:
    """A ``+`` centred on ``px`` (in place; returns ``img``)."""
    if not _finite(px):
        return img
    import cv2

    u, v = float(px[0]), float(px[1])
    th = _thick(img, thickness)
    cv2.line(img, _fx((u - radius, v)), _fx((u + radius, v)), colour, th, cv2.LINE_AA, SHIFT)
    cv2.line(img, _fx((u, v - radius)), _fx((u, v + radius)), colour, th, cv2.LINE_AA, SHIFT)
    return img


def covariance_ellipse(cov_px: np.ndarray, sigma: float = 2.0) -> tuple[tuple[float, float], float]:
    """Half-axes (px) and angle (deg) of the ``sigma`` ellipse of a 2x2 pixel covariance."""
    w, V = np.linalg.eigh(np.asarray(cov_px, float).reshape(2, 2))
    w = np.maximum(w, 0.0)
    angle = float(np.degrees(np.arctan2(V[1, 1], V[0, 1])))
    return (sigma * float(np.sqrt(w[1])), sigma * float(np.sqrt(w[0]))), angle


def draw_tep(img: np.ndarray, tep_px, colour=TEP_SEEN, radius: float = 6.0, cov_px: np.ndarray | None = None,
             sigma: float = 2.0, thickness: int | None = None) -> np.ndarray:
    """The TEP as a cross; with ``cov_px`` (2x2, px^2) also its ``sigma`` uncertainty ellipse."""
    if not _finite(tep_px):
        return img
    draw_cross(img, tep_px, colour, radius, thickness)
    if cov_px is not None and _finite(cov_px):
        import cv2

        (a, b), ang = covariance_ellipse(cov_px, sigma)
        a, b = max(a, 1.0), max(b, 1.0)
        if a < 4 * max(img.shape[:2]):
            cv2.ellipse(img, _fx(tep_px), _fx((a, b)), ang, 0, 360, colour, _thick(img, thickness), cv2.LINE_AA,
                        SHIFT)
    return img


def axis_polyline(camera, T_cam_trocar: np.ndarray, length_mm: float = 3.0, n: int = 12) -> np.ndarray | None:
    """Pixels (n, 2) of the trocar axis from the TEP out along +Z for ``length_mm`` (None when any
    of it is within 1 mm of the camera plane or behind it)."""
    T = np.asarray(T_cam_trocar, float)
    s = np.linspace(0.0, float(length_mm), n)
    pts = np.stack([np.zeros_like(s), np.zeros_like(s), s], axis=1)
    z = (T[:3, :3] @ pts.T).T[:, 2] + T[2, 3]
    if not np.all(z > 1.0):
        return None
    return camera.project_T(T, pts)


def axis_pose(tep_cam: np.ndarray, axis_cam: np.ndarray) -> np.ndarray:
    """A camera-from-trocar transform with the TEP at ``tep_cam`` and +Z along ``axis_cam`` (the
    rotation about the axis is arbitrary: enough to draw the axis)."""
    z = np.asarray(axis_cam, float) / np.linalg.norm(axis_cam)
    x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = tep_cam
    return T


def draw_axis(img: np.ndarray, uv: np.ndarray | None, colour=AXIS, thickness: int | None = None,
              arrow: bool = True) -> np.ndarray:
    """A projected axis polyline (from :func:`axis_polyline`), with an arrow head at its end."""
    if uv is None or len(uv) < 2 or not _finite(uv):
        return img
    import cv2

    th = _thick(img, thickness)
    pts = np.array([_fx(p) for p in uv], np.int32)
    cv2.polylines(img, [pts], False, colour, th, cv2.LINE_AA, SHIFT)
    if arrow:
        d = np.asarray(uv[-1], float) - np.asarray(uv[-2], float)
        if np.linalg.norm(d) > 1e-6:
            d /= np.linalg.norm(d)
            head = 3.0 + 2.0 * th
            for sgn in (1.0, -1.0):
                side = np.asarray(uv[-1]) - head * d + sgn * 0.5 * head * np.array([-d[1], d[0]])
                cv2.line(img, _fx(uv[-1]), _fx(side), colour, th, cv2.LINE_AA, SHIFT)
    return img


def draw_tip(img: np.ndarray, tip_px, colour=TIP_SEEN, predicted: bool = False, radius: float = 5.0,
             thickness: int | None = None) -> np.ndarray:
    """The instrument tip: a filled dot where it is seen, a ring with a centre tick where the
    calibration predicts it."""
    if not _finite(tip_px):
        return img
    import cv2

    th = _thick(img, thickness)
    if predicted:
        cv2.circle(img, _fx(tip_px), int(radius * _SCALE), colour, th, cv2.LINE_AA, SHIFT)
        draw_cross(img, tip_px, colour, 0.4 * radius, th)
    else:
        cv2.circle(img, _fx(tip_px), int(0.6 * radius * _SCALE), colour, -1, cv2.LINE_AA, SHIFT)
    return img


def draw_link(img: np.ndarray, a, b, colour, thickness: int | None = None) -> np.ndarray:
    """A thin line between two pixels (e.g. predicted tip -> TEP target, truth -> prediction)."""
    if not (_finite(a) and _finite(b)):
        return img
    import cv2

    cv2.line(img, _fx(a), _fx(b), colour, _thick(img, thickness), cv2.LINE_AA, SHIFT)
    return img


def draw_text(img: np.ndarray, text: str, org: tuple[int, int], colour=(255, 255, 255), scale: float = 0.45,
              background=(0, 0, 0), thickness: int = 1) -> int:
    """Text with a filled background box at ``org`` (top-left, px); returns the box's bottom."""
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    (w, h), base = cv2.getTextSize(text, font, scale, thickness)
    x, y = int(org[0]), int(org[1])
    if background is not None:
        cv2.rectangle(img, (x, y), (x + w + 6, y + h + base + 4), background, -1)
    cv2.putText(img, text, (x + 3, y + h + 2), font, scale, colour, thickness, cv2.LINE_AA)
    return y + h + base + 4
