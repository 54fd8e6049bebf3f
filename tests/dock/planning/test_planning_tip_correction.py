"""The hand-eye correction from the instrument tip seen in the image (colibri_dock.planning.tip_correction):
the geometry, the robust estimate and its guards, the planner's use of it, and the closed loop
with a hand-eye error large enough to miss the lumen without it."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.kinematics import Kinematics
from colibri_core.schemas import load_trocar_config
from colibri_core.transforms import invert_T, load_transform_yaml, make_T
from colibri_dock.config import DockConfig
from colibri_dock.perception.base import Estimate, FrameTruth
from colibri_dock.perception.geometry import calibrated_tip_px
from colibri_dock.perception.noisy import NoisyPerception
from colibri_dock.perception.oracle import OraclePerception
from colibri_dock.planning import Stage, StagedPlanner
from colibri_dock.planning.tip_correction import TipCorrector, corrected_T_tool_cam
from colibri_dock.sim.trial import SimOptions, TrialRunner, load_sim_setup
from colibri_dock.sim.world import sample_trial
from colibri_dock.stack import load_setup

CAM = CameraModel.from_yaml(default_config_path("camera.yaml"))
T_CAL = load_transform_yaml(default_config_path("hand_eye.yaml"))
GEO = load_trocar_config()


def _off(T, rotvec_deg=(0.3, -0.2, 0.1), t_mm=(0.05, -0.04, 0.03)):
    return T @ make_T(Rotation.from_rotvec(np.deg2rad(rotvec_deg)).as_matrix(), np.asarray(t_mm, float))


def test_corrected_hand_eye_puts_the_tip_on_the_seen_pixel_and_keeps_the_camera_centre():
    T_true = _off(T_CAL)
    seen = calibrated_tip_px(CAM, T_true)
    before = np.linalg.norm(calibrated_tip_px(CAM, T_CAL) - seen)
    assert before > 5.0  # the calibration error is visible in the image
    T_corr = corrected_T_tool_cam(CAM, T_CAL, seen)
    np.testing.assert_allclose(calibrated_tip_px(CAM, T_corr), seen, atol=1e-6)
    np.testing.assert_allclose(T_corr[:3, 3], T_CAL[:3, 3])
    R = T_corr[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    # the tip's distance from the camera is kept (a rotation about the camera centre)
    assert np.linalg.norm(invert_T(T_corr)[:3, 3]) == pytest.approx(np.linalg.norm(invert_T(T_CAL)[:3, 3]))
    # ... and seeing the tip where the calibration puts it changes nothing
    np.testing.assert_allclose(corrected_T_tool_cam(CAM, T_CAL, calibrated_tip_px(CAM, T_CAL)), T_CAL, atol=1e-12)


def test_corrector_median_ignores_outliers_and_follows_its_schedule():
    rng = np.random.default_rng(0)
    true_px = calibrated_tip_px(CAM, _off(T_CAL))
    tc = TipCorrector(CAM, T_CAL, min_frames=5, refine_frames=20)
    updates = []
    for i in range(30):
        px = true_px + rng.normal(0, 0.5, 2)
        if i in (1, 7, 12):
            px = px + np.array([80.0, -60.0])  # misdetections
        tc.add(px)
        if tc.update() is not None:
            updates.append(tc.status.sightings)
    assert updates == [5, 10, 20]  # then frozen
    assert tc.frozen and tc.status.sightings == 20
    assert tc.status.state == "corrected"
    assert np.linalg.norm(calibrated_tip_px(CAM, tc.T_tool_cam) - true_px) < 0.5


def test_corrector_refuses_scattered_sightings_and_flags_a_far_tip():
    rng = np.random.default_rng(1)
    pred = calibrated_tip_px(CAM, T_CAL)
    scattered = TipCorrector(CAM, T_CAL, min_frames=10, max_spread_px=3.0)
    for _ in range(10):
        scattered.add(pred + rng.normal(0, 15.0, 2))
    assert scattered.update() is None and scattered.status.state == "unreliable"
    np.testing.assert_array_equal(scattered.T_tool_cam, T_CAL)
    far = TipCorrector(CAM, T_CAL, min_frames=5, max_correction_px=40.0)
    for _ in range(5):
        far.add(pred + np.array([45.0, 0.0]) + rng.normal(0, 0.3, 2))
    assert far.update() is None and far.status.state == "too_far"
    assert far.status.correction_px[0] == pytest.approx(45.0, abs=1.0)


def _planner(cfg=None):
    return StagedPlanner(cfg or DockConfig(), Kinematics(), CAM, T_CAL, GEO.trocar)


def _estimate(t, tip_px):
    return Estimate(found=True, timestamp=t, tep_px=np.array([640.0, 400.0]), axis_cam=np.array([0.0, 0.3, -1.0]),
                    confidence=1.0, tip_px=tip_px)


def test_planner_aborts_with_a_clear_reason_when_the_tip_is_far_from_the_calibration():
    p = _planner()
    q = Kinematics().inverse(make_T(np.eye(3), [0.0, 0.0, 5.0]))
    far = calibrated_tip_px(CAM, T_CAL) + np.array([0.0, 60.0])
    for i in range(10):
        st = p.step(i / 30, q, _estimate(i / 30, far))
        if st.finished:
            break
    assert p.stage == Stage.ABORTED
    assert "instrument tip seen 60.0 px from where the hand-eye calibration puts it" in p.reason
    assert st.command.kind == "stop"


def test_acquire_waits_for_the_tip_then_goes_on_without_it():
    cfg = DockConfig()
    cfg.planner.tip.wait_s = 0.3
    p = _planner(cfg)
    q = Kinematics().inverse(make_T(np.eye(3), [0.0, 0.0, 5.0]))
    stages = []
    for i in range(20):
        p.step(i / 30, q, _estimate(i / 30, None))
        stages.append((i / 30, p.stage))
    left = [t for t, s in stages if s != Stage.ACQUIRE]
    assert left and left[0] > 0.3 - 1e-9  # waited for tip sightings ...
    assert p.tip.status.state == "not_seen"  # ... then used the calibration alone
    # with sightings from the first frame, acquire ends as soon as it has min_frames of them
    p2 = _planner(cfg)
    seen = calibrated_tip_px(CAM, T_CAL) + np.array([3.0, -2.0])
    i = 0
    while p2.stage == Stage.ACQUIRE and i < 20:
        p2.step(i / 30, q, _estimate(i / 30, seen))
        i += 1
    assert p2.stage != Stage.ACQUIRE and i <= cfg.planner.tip.min_frames + 1
    assert p2.tip.status.state == "corrected"
    np.testing.assert_allclose(calibrated_tip_px(CAM, p2.T_tool_cam), seen, atol=1e-6)


def test_noisy_perception_sees_the_tip_with_its_bias_and_noise():
    cfg = DockConfig().perception.noisy
    cfg.tip_detect_prob, cfg.tip_outlier_prob = 0.8, 0.0
    cfg.tip_sigma_px, cfg.tip_bias_sigma_px = 0.5, 2.0
    p = NoisyPerception(CAM, GEO.trocar, cfg, seed=3)
    T_cam_tool = invert_T(_off(T_CAL))
    true_px = calibrated_tip_px(CAM, invert_T(T_cam_tool))
    T_cam_trocar = make_T(np.eye(3), [1.0, 3.0, 45.0])
    tips = []
    for i in range(300):
        e = p._corrupt(OraclePerception(CAM, GEO.trocar).truth_estimate(
            FrameTruth(i / 30, T_cam_trocar, i, T_cam_tool=T_cam_tool)))
        if e.found and e.tip_px is not None:
            tips.append(e.tip_px)
    tips = np.array(tips)
    assert 0.7 < len(tips) / 300 < 0.85
    np.testing.assert_allclose(tips.mean(axis=0) - true_px, p.tip_bias_px, atol=0.15)
    assert np.linalg.norm(p.tip_bias_px) > 0.1
    assert 0.4 < tips.std(axis=0).mean() < 0.6


@pytest.fixture(scope="module")
def setup():
    cfg = DockConfig()
    camera, geometry, robot_cfg, T_tool_cam = load_sim_setup(cfg)
    return camera, geometry, robot_cfg, T_tool_cam


@pytest.mark.parametrize("tip_on,gate_on", [(False, False), (False, True), (True, True)])
def test_closed_loop_with_a_large_hand_eye_error_docks_only_with_the_tip_correction(setup, tip_on, gate_on):
    camera, geometry, robot_cfg, T_tool_cam = setup
    cfg = DockConfig()
    cfg.perception.kind = "oracle"
    cfg.sim.trocar_motion_amplitude_mm = 0.0
    cfg.planner.tip.enabled = tip_on
    cfg.planner.gate.enabled = gate_on
    cfg.planner.gate.max_retries = 0
    spec = sample_trial(cfg.sim, Kinematics(robot_cfg), camera, geometry, T_tool_cam, seed=4, index=2)
    # ~0.6 deg + 0.11 mm: 23 px in the image, ~0.5 mm off the lumen centre without a correction
    spec = dataclasses.replace(spec, T_tool_cam_true=_off(T_tool_cam, (0.5, 0.3, 0.0), (0.1, -0.05, 0.0)))
    res = TrialRunner(cfg, load_setup(cfg), SimOptions(perception="oracle")).run(spec)
    assert res.tip["calibration_error_px"] > 12.0
    if tip_on:
        assert res.success and not res.violations, (res.outcome, res.reason, res.lateral_mm)
        assert res.lateral_mm < 0.08
        assert res.tip["state"] == "corrected" and res.tip["residual_px"] < 0.05
        # below the entry plane the tip stays inside the lumen (the insertion's sideways drift)
        assert res.inside_lateral_max_mm is not None and res.inside_lateral_max_mm < 0.2
    elif gate_on:   # the tip is seen ~23 px from the detected TEP: the gate refuses the insertion
        assert res.lateral_mm is None and not res.contact["checks"] and res.stopped
        assert "instrument tip is seen" in res.reason and res.tip["state"] == "off"
    else:           # ... without it the tip lands on the hub's top face beside the lumen and goes on into the eye
        assert not res.success and res.lateral_mm > 0.325 and res.tip["state"] == "off"
        assert res.violations[:2] == ["trocar_contact", "eye_contact"] and res.contact["first_body"] == "hub"


def test_a_far_tip_is_flagged_even_when_its_sightings_scatter():
    rng = np.random.default_rng(2)
    far = TipCorrector(CAM, T_CAL, min_frames=10, max_spread_px=3.0, max_correction_px=40.0)
    for _ in range(10):
        far.add(calibrated_tip_px(CAM, T_CAL) + np.array([100.0, 0.0]) + rng.normal(0, 15.0, 2))
    assert far.update() is None and far.status.state == "too_far"


def _estimates_along_a_line(n, tip_px=None):
    """A still robot's view: the TEP drifting slowly across the image (so the rays differ)."""
    return [Estimate(found=True, timestamp=i / 30, tep_px=np.array([600.0 + i, 380.0 - 0.5 * i]),
                     axis_cam=np.array([0.05, 0.3, -1.0]), confidence=1.0, hub_major_px=80.0, tip_px=tip_px)
            for i in range(n)]


def test_required_tip_aborts_acquire_and_the_wait_starts_after_the_operator_hold():
    cfg = DockConfig()
    cfg.planner.tip.wait_s, cfg.planner.tip.required = 0.3, True
    p = _planner(cfg)
    q = Kinematics().inverse(make_T(np.eye(3), [0.0, 0.0, 5.0]))
    ests = _estimates_along_a_line(40)
    for e in ests[:18]:  # 0.6 s on operator hold: the wait has not started
        p.step(e.timestamp, q, e, hold=True)
    assert p.stage == Stage.ACQUIRE
    t_abort = None
    for e in ests[18:]:
        st = p.step(e.timestamp, q, e)
        if p.stage == Stage.ABORTED:
            t_abort = e.timestamp
            break
    assert t_abort is not None and t_abort >= 0.6 + 0.3 - 1e-9
    assert p.reason.startswith("instrument tip not seen in 0.3 s (0 sightings, need 5)")
    assert st.command.kind == "stop"


def test_corrections_replay_to_the_same_estimate_as_the_final_hand_eye_from_the_start():
    """Each correction re-places the kept rays: the result equals a planner that had the final
    corrected hand-eye all along (the hub depths and rejections are recounted, not accumulated)."""
    seen = calibrated_tip_px(CAM, _off(T_CAL))
    cfg = DockConfig()
    cfg.planner.tip.wait_s = 10.0   # stay in acquire: only the estimator is compared
    cfg.planner.acquire_frames = 100
    a = _planner(cfg)
    q = Kinematics().inverse(make_T(np.eye(3), [0.0, 0.0, 5.0]))
    rng = np.random.default_rng(4)
    ests = _estimates_along_a_line(60)
    for e in ests:
        e.tip_px = seen + rng.normal(0, 0.3, 2)
        a.step(e.timestamp, q, e)
    assert a.hand_eye_revision == 4 and a.tip.frozen  # at 5, 10, 20, 40 sightings
    cfg_b = DockConfig.model_validate(cfg.model_dump())
    cfg_b.planner.tip.enabled = False
    b = StagedPlanner(cfg_b, Kinematics(), CAM, a.T_tool_cam, GEO.trocar)
    for e in ests:
        b.step(e.timestamp, q, e)
    np.testing.assert_allclose(a.tep_base, b.tep_base, atol=1e-9)
    np.testing.assert_allclose(a.axis_base, b.axis_base, atol=1e-9)
    assert (a.hub_depths, a.rejected_frames) == (b.hub_depths, b.rejected_frames)
    assert a.hub_depths > 0 and a.hub_depths + a.rejected_frames == len(ests)  # each estimate counted once


def test_the_hand_eye_is_frozen_from_the_approach_on():
    """A tip first seen (or seen far off) once the approach has begun changes nothing: no late jump
    of the TEP estimate, no abort halfway through the insertion."""
    cfg = DockConfig()
    cfg.planner.tip.wait_s = 0.1
    p = _planner(cfg)
    q = Kinematics().inverse(make_T(np.eye(3), [0.0, 0.0, 5.0]))
    ests = _estimates_along_a_line(30)
    for e in ests[:10]:
        p.step(e.timestamp, q, e)
    assert p.stage != Stage.ACQUIRE and p.tip.status.state == "not_seen"
    far = calibrated_tip_px(CAM, T_CAL) + np.array([0.0, 60.0])
    for stage in (Stage.APPROACH, Stage.INSERT):
        p.stage = stage
        for e in ests[10:20]:
            e.tip_px = far
            p._ingest(e, e.timestamp)
        assert p.tip.status.sightings == 0 and p.hand_eye_revision == 0
        assert p.tip.status.state == "not_seen" and p.stage == stage
    np.testing.assert_array_equal(p.T_tool_cam, T_CAL)


@pytest.mark.parametrize("override, words", [
    ({"perception": {"learned": {"tip_search_px": 30.0}}},
     "perception.learned.tip_search_px (30) must exceed planner.tip.max_correction_px (40)"),
    ({"perception": {"learned": {"tip_frames": 10}}},
     "perception.learned.tip_frames (10) must be 0 or >= planner.tip.refine_frames (40)"),
])
def test_tip_settings_that_disagree_are_one_clear_config_error(override, words):
    from colibri_core.config import ConfigError
    from colibri_dock.config import load_dock_config

    with pytest.raises(ConfigError) as exc:
        load_dock_config(overrides=override)
    line = str(exc.value)
    assert words in line and "\n" not in line and "got {" not in line
    # consistent settings load
    ok = {"perception": {"learned": {"tip_search_px": 80.0, "tip_frames": 0}}}
    assert load_dock_config(overrides=ok).perception.learned.tip_search_px == 80.0
