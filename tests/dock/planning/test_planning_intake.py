"""The planner's intake: the trocar axis window and where its axes come from."""

import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.kinematics import Kinematics
from colibri_core.rotations import angle_between_axes
from colibri_core.schemas import load_trocar_config
from colibri_core.transforms import invert_T, load_transform_yaml
from colibri_dock.config import DockConfig
from colibri_dock.perception.base import Estimate
from colibri_dock.planning import Stage
from colibri_dock.planning.intake import BaseFrameEstimates
from colibri_dock.replan import estimate_from_json

CAM = CameraModel.from_yaml(default_config_path("camera.yaml"))
KIN = Kinematics()
T_TOOL_CAM = load_transform_yaml(default_config_path("hand_eye.yaml"))
TROCAR = load_trocar_config().trocar


def _tilted(axis: np.ndarray, deg: float) -> np.ndarray:
    side = np.cross(axis, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    out = np.cos(np.radians(deg)) * axis + np.sin(np.radians(deg)) * side
    return out / np.linalg.norm(out)


@pytest.mark.parametrize("fit_min, expect_deg", [(0, (3.0, 9.0)), (5, (0.0, 0.05)), (20, (3.0, 9.0))])
def test_the_axis_window_uses_the_fitted_axes_alone_once_it_holds_enough(fit_min, expect_deg):
    """20 network axes 8 deg off (they err per view) and 6 fitted ones on the truth: the window's
    mean is the network's unless ``axis_fit_min`` lets the 6 fitted axes decide (not with 20)."""
    cfg = DockConfig()
    cfg.planner.axis_fit_min = fit_min
    est = BaseFrameEstimates(cfg, KIN, CAM, T_TOOL_CAM, TROCAR)
    q = np.zeros(5)
    est.record_joints(0.0, q)
    T_cam_base = invert_T(est.T_base_cam(q))
    tep_cam = np.array([0.5, -0.3, 42.0])
    axis_cam = -tep_cam / np.linalg.norm(tep_cam)
    axis_cam = _tilted(axis_cam, 20.0)                    # the trocar tilted to the view
    tep_px = CAM.project(tep_cam[None])[0]
    for i in range(26):
        fitted = i % 4 == 0 and i < 24                    # 6 of them, spread through the window
        a = axis_cam if fitted else _tilted(axis_cam, 8.0)
        e = Estimate(True, 0.01 * i, tep_px, a, 0.9, extra={"axis_source": "fit" if fitted else "net"})
        est.ingest(estimate_from_json(e.to_json()), 0.01 * i, Stage.ALIGN_AXIS)   # as logged and replayed
    truth_base = T_cam_base[:3, :3].T @ axis_cam
    err = np.degrees(angle_between_axes(est.axis_base, truth_base))
    assert expect_deg[0] <= err <= expect_deg[1]
    # the gate's spread check looks at the axes the mean is made of
    assert len(est.checked_axes()) == (6 if est.axis_from_fit else 26) and est.axis_from_fit == (fit_min == 5)


def test_the_first_fitted_axes_do_not_lock_the_window_against_the_later_ones():
    """Render trial 2030/11: the fit's first two axes 18 deg off (a wrong minimum), then six on the
    truth. The outlier gate used to measure the later ones against the mean of the first two and drop
    them all, so the window's mean stayed 18 deg off and went into the insertion; a fitted axis is now
    kept (the fit's acceptance decided it) and the robust mean of the fitted axes finds the truth. A
    network axis that far off is still dropped."""
    cfg = DockConfig()
    cfg.planner.axis_fit_min = 2
    est = BaseFrameEstimates(cfg, KIN, CAM, T_TOOL_CAM, TROCAR)
    q = np.zeros(5)
    est.record_joints(0.0, q)
    T_cam_base = invert_T(est.T_base_cam(q))
    tep_cam = np.array([0.5, -0.3, 42.0])
    axis_cam = _tilted(-tep_cam / np.linalg.norm(tep_cam), 20.0)
    tep_px = CAM.project(tep_cam[None])[0]
    axes = [("net", _tilted(axis_cam, 8.0))] * 4 + [("fit", _tilted(axis_cam, 18.0))] * 2 + [("fit", axis_cam)] * 6
    axes.append(("net", _tilted(axis_cam, 30.0)))      # a network outlier, 12+ deg from the window
    for i, (src, a) in enumerate(axes):
        e = Estimate(True, 0.01 * i, tep_px, a, 0.9, extra={"axis_source": src})
        est.ingest(e, 0.01 * i, Stage.ALIGN_XY)
    truth_base = T_cam_base[:3, :3].T @ axis_cam
    assert est.axis_from_fit and est.fitted_axes() == 8
    assert np.degrees(angle_between_axes(est.axis_base, truth_base)) < 0.5
    assert len(est.axes()) == 12                        # the network outlier's axis dropped, its TEP kept


@pytest.mark.parametrize("k_min, n_views, expect_turn", [(10, 12, False), (4, 12, True), (4, 7, False), (4, 30, True)])
def test_the_turn_with_the_view_is_judged_on_fewer_views_where_the_group_minimum_allows(k_min, n_views, expect_turn):
    """Half the views from one side see the axis 17 deg off (a fit wrong from there), the others the
    truth: with groups of at least ``k_min`` views the two sides are compared as soon as both hold
    that many (10 for the network's axes: 20 views; 4 for the fit's: 8)."""
    from colibri_dock.planning.intake import AxisViews

    truth = np.array([0.0, 0.0, 1.0])
    views = AxisViews(k_min)
    for i in range(n_views):
        first_side = i < n_views // 2
        ray = _tilted(-truth, 0.0 if first_side else 15.0)
        views.add(ray, _tilted(truth, 17.0) if first_side else truth)
    view_change, axis_change = views.spread()
    assert (axis_change > np.radians(16.0)) == expect_turn
    assert (view_change > np.radians(14.0)) == expect_turn
    views.clear()
    assert views.spread() == (0.0, 0.0) and views.k_min == k_min
