"""The noisy perception's second axis source: the trocar-model fit's axes on a share of the frames
(``fit_axis_prob``), labelled as the learned perception labels them, the other noise unchanged."""

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.rotations import angle_between_axes
from colibri_core.schemas import load_trocar_config
from colibri_core.transforms import make_T
from colibri_dock.config import NoisyPerceptionConfig
from colibri_dock.perception.base import FrameTruth
from colibri_dock.perception.noisy import NoisyPerception

CAM = CameraModel.from_yaml(default_config_path("camera.yaml"))
DEG = np.pi / 180


def _estimates(**overrides):
    cfg = NoisyPerceptionConfig(latency_s=0.0, latency_jitter_s=0.0, occlusion_rate_hz=0.0, dropout_prob=0.05,
                                axis_sigma_rad=6 * DEG, axis_outlier_prob=0.0, **overrides)
    p = NoisyPerception(CAM, load_trocar_config().trocar, cfg, seed=3)
    T = make_T(np.diag([1.0, -1.0, -1.0]), [1.0, 0.5, 45.0])   # trocar +Z towards the camera
    out = [p.process(truth=FrameTruth(i / 30, T, frame_index=i), now=i / 30) for i in range(400)]
    return [e for e in out if e is not None and e.found], T[:3, 2]


def test_fit_axes_come_on_their_share_of_frames_with_their_own_error():
    plain, true = _estimates()
    mixed, _ = _estimates(fit_axis_prob=0.3, fit_axis_sigma_rad=0.5 * DEG)
    assert all("axis_source" not in e.extra for e in plain)        # without the fit: no source, as before
    sources = [e.extra["axis_source"] for e in mixed]
    assert set(sources) == {"fit", "net"} and 0.2 < sources.count("fit") / len(sources) < 0.4
    err = {s: np.degrees(np.median([angle_between_axes(e.axis_cam, true) for e in mixed
                                    if e.extra["axis_source"] == s])) for s in ("fit", "net")}
    assert err["fit"] < 1.0 < 4.0 < err["net"], err
    # the rest of the noise draws from its own streams: the same dropouts, TEP pixels and net axes
    assert [e.frame_index for e in mixed] == [e.frame_index for e in plain]
    assert np.allclose([e.tep_px for e in mixed], [e.tep_px for e in plain])
    net = [i for i, s in enumerate(sources) if s == "net"]
    assert np.allclose([mixed[i].axis_cam for i in net], [plain[i].axis_cam for i in net])


def test_the_fit_tilt_fault_turns_the_fitted_axis_towards_the_line_of_sight_near_the_axis_only():
    from colibri_dock.perception.oracle import WrongPerception

    w = WrongPerception(fit_tilt_deg=15.0)
    axis = np.array([0.0, 0.0, 1.0])

    def ray_at(view_deg):   # camera->TEP, the camera view_deg from the axis
        v = np.radians(view_deg)
        return -np.array([np.sin(v), 0.0, np.cos(v)])

    for view_deg, expect_deg, expect_view_deg in ((21.0, 15.0, 6.0), (10.0, 10.0, 0.0), (30.0, 0.0, 30.0)):
        got = w.fit_axis(axis, ray_at(view_deg), t=1.0)
        assert np.isclose(np.linalg.norm(got), 1.0)
        assert np.isclose(np.degrees(np.arccos(got @ axis)), expect_deg, atol=1e-6)        # not past the line of sight
        assert np.isclose(np.degrees(np.arccos(np.clip(got @ -ray_at(view_deg), -1, 1))), expect_view_deg, atol=1e-6)
    assert np.array_equal(WrongPerception(fit_tilt_deg=15.0, start_s=2.0).fit_axis(axis, ray_at(21.0), t=1.0), axis)
