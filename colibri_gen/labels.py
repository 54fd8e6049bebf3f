"""Frame labels from the sampled parameters (pure numpy): what the generator writes and what
``verify`` recomputes."""

from __future__ import annotations

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.dataset import FrameLabel
from colibri_gen.sampling import FrameParams

PARAM_KEYS_DROPPED = ("frame_id", "seed")  # already top-level label fields


def pose_label(params: FrameParams, camera: CameraModel) -> dict:
    """``R_cam_trocar``, ``t_cam_trocar_mm``, ``axis_cam`` and the (distorted) TEP pixel."""
    T = params.T_cam_trocar
    R, t = T[:3, :3], T[:3, 3]
    return {"R_cam_trocar": R.tolist(), "t_cam_trocar_mm": t.tolist(), "axis_cam": R[:, 2].tolist(),
            "tep_px": camera.project(t)[0].tolist()}


def make_label(params: FrameParams, camera: CameraModel, tep_visible: bool, tep_in_image: bool,
               files: dict[str, str] | None = None) -> FrameLabel:
    pose = pose_label(params, camera)
    p = params.to_dict()
    for k in PARAM_KEYS_DROPPED:
        p.pop(k, None)
    p["tep_in_image"] = bool(tep_in_image)
    return FrameLabel(frame_id=params.frame_id, files=dict(files or {}), tep_px=pose["tep_px"],
                      tep_visible=bool(tep_visible), R_cam_trocar=pose["R_cam_trocar"],
                      t_cam_trocar_mm=pose["t_cam_trocar_mm"], axis_cam=pose["axis_cam"], seed=params.seed,
                      params=p)


def label_heatmap(label: FrameLabel, camera: CameraModel, sigma: float, radius: float) -> np.ndarray:
    """The heatmap target: a Gaussian at the sub-pixel TEP; all zero when the TEP is not visible."""
    from colibri_core.heatmap import gaussian_heatmap

    tep = label.tep_px if label.tep_visible else None
    return gaussian_heatmap(camera.width, camera.height, tep, sigma, radius)
