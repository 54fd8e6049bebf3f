"""Planner units, continued: the pre-insertion gate in the unit loop (``planning_loop.Loop``) and
the holds that wait for a focused view (a hub size the depth of field hid, the trocar-model fit's
axes), the tip hiding the TEP on the ray."""

import numpy as np
import pytest

from colibri_core.config import default_config_path
from colibri_core.rotations import angle_between_axes
from colibri_core.transforms import invert_T, make_T
from colibri_dock.config import DockConfig
from colibri_dock.perception.oracle import WrongPerception
from colibri_dock.planning import Stage, StagedPlanner
from tests.dock.planning.planning_loop import CAM, GEO, KIN, T_TOOL_CAM, Loop, world


def test_gate_passes_on_true_perception_and_records_what_it_measured():
    loop = Loop()
    loop.run_until(Stage.DONE)
    assert loop.planner.stage == Stage.DONE and Stage.RETREAT not in loop.transitions
    (ev,) = loop.planner.gate_events
    assert ev["ok"] and ev["ray_spread_mm"] < 0.02 and ev["axis_spread_rad"] < 1e-3
    assert abs(ev["hub_minus_ray_mm"]) < 0.2 and ev["ray_depth_std_mm"] < loop.cfg.planner.gate.max_ray_std_mm
    assert ev["tip_tep_offset_px"] < 0.5 * ev["tip_tep_limit_px"]


def _retreats(loop, stop_at=Stage.ABORTED):
    """(tip, axis) at each retreat's start and end, until ``stop_at``."""
    out = []
    while loop.planner.stage != stop_at and loop.t < 120.0:
        before = loop.planner.stage
        loop.step()
        if loop.planner.stage == Stage.RETREAT and before != Stage.RETREAT:
            out.append([loop.tip_and_axis()])
        elif before == Stage.RETREAT and loop.planner.stage != Stage.RETREAT:
            out[-1].append(loop.tip_and_axis())
    return out


def test_a_confident_tep_off_the_trocar_is_refused_retreats_and_aborts_cleanly():
    """The TEP reported 3 mm beside the true one (consistent in every view, no hub there): the gate
    refuses it before the insertion, the tool backs off along its axis, acquires afresh, and after
    ``max_retries`` aborts with a commanded stop; it never inserts."""
    cfg = DockConfig()
    cfg.planner.gate.max_retries = 1
    loop = Loop(cfg)
    loop.oracle.inject(WrongPerception(tep_bias_mm=3.0, direction_rad=0.7))
    retreats = _retreats(loop)
    assert loop.planner.stage == Stage.ABORTED and Stage.INSERT not in loop.transitions
    assert loop.planner.reason.startswith("pre-insertion gate failed 2 times, last: no hub measured")
    assert loop.transitions.count(Stage.RETREAT) == 2 and loop.planner.gate_failures == 2
    i = loop.transitions.index(Stage.RETREAT)
    assert loop.transitions[i + 1] == Stage.ACQUIRE   # re-acquired after the first failure
    for (p0, d0), (p1, d1) in retreats:   # straight back along the axis (from where the gate failed)
        back = p1 - p0
        assert back @ d0 == pytest.approx(-cfg.planner.gate.retreat_mm, abs=0.25)
        assert np.linalg.norm(back - (back @ d0) * d0) < 0.1 and angle_between_axes(d0, d1) < 1e-3
    assert [loop.step().command.kind for _ in range(3)][0] in ("stop", "hold")


def test_a_hub_depth_the_rays_contradict_retreats_while_still_aligning():
    """The hub looks 25 % smaller (the TEP ~11 mm too far): as soon as the rays can tell, the planner
    backs off, long before the tip reaches the trocar."""
    cfg = DockConfig()
    cfg.planner.gate.max_retries = 0
    loop = Loop(cfg)
    loop.oracle.inject(WrongPerception(hub_scale=0.8))
    closest = np.inf
    while not loop.step().finished and loop.t < 30.0:
        tip, _ = loop.tip_and_axis()
        closest = min(closest, float(np.linalg.norm(tip - loop.T_bt[:3, 3])))
    ev = loop.planner.gate_events[0]
    assert not ev["ok"] and ev["stage"] in ("align_axis", "align_xy") and ev["hub_minus_ray_mm"] > 5.0
    assert loop.planner.stage == Stage.ABORTED and "the hub size puts the TEP +" in loop.planner.reason
    assert closest > 3.0


def test_the_tip_seen_off_the_detected_tep_fails_the_gate():
    """A hand-eye calibration 0.5 deg off and no tip correction: the planner's geometry docks
    0.3 mm beside the TEP; in the image the seen tip is ~15 px from the detected TEP, and the gate
    refuses the insertion. With the correction on, the same calibration docks."""
    from scipy.spatial.transform import Rotation

    T_off = T_TOOL_CAM.copy()
    T_off[:3, :3] = T_off[:3, :3] @ Rotation.from_rotvec([np.deg2rad(0.5), 0.0, 0.0]).as_matrix()
    cfg = DockConfig()
    cfg.planner.tip.enabled = False
    cfg.planner.gate.max_retries = 0
    loop = Loop(cfg, T_calib=T_off)
    loop.run_until(Stage.ABORTED, max_s=40.0)
    ev = loop.planner.gate_events[-1]
    assert not ev["ok"] and ev["tip_tep_offset_px"] > ev["tip_tep_limit_px"] > 5.0
    assert "instrument tip is seen" in loop.planner.reason and Stage.INSERT not in loop.transitions
    corrected = Loop(DockConfig(), T_calib=T_off)
    corrected.run_until(Stage.DONE, max_s=40.0)
    assert corrected.planner.stage == Stage.DONE and corrected.planner.gate_events[-1]["ok"]


def _defocused_far(loop, distance_mm: float, say_why: bool = True) -> None:
    """The loop's oracle loses the hub size while the TEP is farther than ``distance_mm`` from the
    camera (a hub the depth of field blurs), saying why (``hub_refused``) unless ``say_why`` is off."""
    process = loop.oracle.process

    def blurred(*args, **kwargs):
        est = process(*args, **kwargs)
        if est is not None and est.found and np.linalg.norm(kwargs["truth"].T_cam_trocar[:3, 3]) > distance_mm:
            est.hub_major_px = None
            est.extra = {**(est.extra or {}), "hub_refused": "defocused (blur disc 12 px > 9)" if say_why else ""}
        return est

    loop.oracle.process = blurred


def test_a_hub_blurred_by_the_depth_of_field_is_waited_for_while_the_tip_closes_in():
    """From the start the hub is out of focus (no size beyond 44 mm from the camera): the gate does
    not count those frames against the detection, align-xy does not hand over to the approach, and
    the overlap approach closes in until the hub focuses; then it docks without a retreat. The same
    frames without the reason are a detection the trocar's shape never confirmed: refused."""
    loop = Loop()
    d0 = np.linalg.norm((invert_T(KIN.forward(loop.q) @ T_TOOL_CAM) @ loop.T_bt)[:3, 3])
    assert d0 > 45.0                                    # the start is out of focus
    _defocused_far(loop, 44.0)
    loop.run_until(Stage.DONE, max_s=40.0)
    assert loop.planner.stage == Stage.DONE and Stage.RETREAT not in loop.transitions
    assert loop.planner.estimates.hub_depths > 0 and loop.planner.estimates.hub_defocused > 0
    silent = Loop()
    silent.cfg.planner.gate.max_retries = 0
    _defocused_far(silent, 44.0, say_why=False)
    silent.run_until(Stage.ABORTED, max_s=40.0)
    assert silent.planner.stage == Stage.ABORTED and "no hub measured" in silent.planner.reason


def _hidden_by_the_tip(loop, radius_px: float = 30.0) -> None:
    """The loop's oracle misses the TEP while the instrument tip's image is within ``radius_px`` of
    it (the shaft covers the lumen, as on renders)."""
    from colibri_dock.perception.base import Estimate

    process = loop.oracle.process
    tip_px = CAM.project(invert_T(T_TOOL_CAM)[:3, 3][None])[0]

    def occluded(*args, **kwargs):
        est = process(*args, **kwargs)
        tep_px = CAM.project(kwargs["truth"].T_cam_trocar[:3, 3][None])[0]
        if est is not None and est.found and np.linalg.norm(tep_px - tip_px) < radius_px:
            return Estimate.missing(est.timestamp, est.frame_index, reason="not_found")
        return est

    loop.oracle.process = occluded


@pytest.mark.parametrize("standoff_mm", [1.5, 0.0])
def test_align_xy_keeps_the_tip_beside_the_ray_until_a_focused_hub_confirms_the_depth(standoff_mm):
    """Defocused far, hidden by the tip on the ray: aligned on the ray before the hub focused, the
    tip hides the TEP and the depth is never confirmed (renders: 'trocar lost in align-xy'). With
    the standoff align-xy waits beside the ray, the hub focuses, the gate confirms, it docks."""
    cfg = DockConfig()
    cfg.planner.hub_standoff_mm = standoff_mm
    loop = Loop(cfg)
    loop.T_bt, loop.q = world(10.0, dist=14.0)        # the tip 14 mm out: the hub focuses late
    _defocused_far(loop, 44.0)
    _hidden_by_the_tip(loop)
    loop.run_until(Stage.DONE, max_s=40.0)
    if standoff_mm > 0:
        assert loop.planner.stage == Stage.DONE, loop.planner.reason
        assert loop.planner.estimates.hub_depths > 0
    else:
        assert loop.planner.stage == Stage.ABORTED and "lost" in loop.planner.reason


@pytest.mark.parametrize("with_optics", [True, False])
def test_waiting_for_a_defocused_hub_the_tip_closes_in_to_where_the_lens_images_it_sharp(with_optics):
    """The hub only measurable within 43 mm of the camera: holding the hub's worst error (10 % of
    the distance) from the TEP keeps the camera beyond that, so align-xy waits until it times out.
    Knowing the lens, the hold closes in to where the blur disc is ``hub_focus_blur_px`` (42.3 mm
    here), the rays' own margin kept: the hub focuses, the gate confirms it, the tip docks."""
    from colibri_core.camera import read_camera_optics

    optics = read_camera_optics(default_config_path("camera.yaml"))
    loop = Loop()
    if with_optics:
        loop.planner = StagedPlanner(loop.cfg, KIN, CAM, T_TOOL_CAM, GEO.trocar, optics=optics)
        assert loop.planner.sharp_far_mm == pytest.approx(optics.sharp_far_mm(CAM, 3.5)) and \
            loop.planner.sharp_far_mm < 43.0
    _defocused_far(loop, 43.0)
    loop.run_until(Stage.DONE, max_s=40.0)
    if with_optics:
        assert loop.planner.stage == Stage.DONE, loop.planner.reason
        assert loop.planner.estimates.hub_depths > 0 and Stage.RETREAT not in loop.transitions
    else:
        assert loop.planner.stage == Stage.ABORTED and "align_xy timed out" in loop.planner.reason


def _fitted_near(loop, distance_mm: float, bias_deg: float = 9.0) -> None:
    """The loop's oracle as a perception that fits the trocar model: within ``distance_mm`` of the
    camera the fit's exact axis (``axis_source`` "fit"), farther the axis network's, wrong by
    ``bias_deg`` about the trocar's own x axis (the per-trial error every view shares)."""
    process = loop.oracle.process
    R_bias = make_T(np.eye(3), np.zeros(3))[:3, :3]
    c, s = np.cos(np.radians(bias_deg)), np.sin(np.radians(bias_deg))
    R_bias[1:, 1:] = [[c, -s], [s, c]]

    def fitted(*args, **kwargs):
        est = process(*args, **kwargs)
        T_ct = kwargs["truth"].T_cam_trocar
        if est is not None and est.found:
            near = np.linalg.norm(T_ct[:3, 3]) <= distance_mm
            est.axis_cam = T_ct[:3, 2] if near else T_ct[:3, :3] @ R_bias[:, 2]
            est.extra = {**(est.extra or {}), "axis_source": "fit" if near else "net"}
        return est

    loop.oracle.process = fitted


@pytest.mark.parametrize("fit_focus_s", [2.0, 0.0])
def test_waiting_for_the_fits_axes_the_tip_holds_beside_the_ray_where_the_lens_focuses(fit_focus_s):
    """The trocar-model fit holds only within 42.6 mm of the camera (defocused beyond), the tip on
    the ray hides the trocar, the axis network is 9 deg off: aligned on the ray from afar, the fit
    never reads a frame and the gate refuses the network's axis (retreats, abort). With
    ``planner.fit_focus_s`` align-xy waits beside the ray, closing in to the focused distance: the
    fit's axes come, the gate passes on them, it docks on the true axis."""
    from colibri_core.camera import read_camera_optics

    cfg = DockConfig()
    cfg.planner.axis_fit_min, cfg.planner.gate.min_fit_axes = 2, 2
    cfg.planner.gate.max_retries = 1
    cfg.planner.fit_focus_s = fit_focus_s
    loop = Loop(cfg)
    optics = read_camera_optics(default_config_path("camera.yaml"))
    loop.planner = StagedPlanner(cfg, KIN, CAM, T_TOOL_CAM, GEO.trocar, optics=optics, fits_trocar=True)
    assert loop.planner.sharp_far_mm < 42.6
    _fitted_near(loop, 42.6)
    _hidden_by_the_tip(loop)
    loop.run_until(Stage.DONE, max_s=40.0)
    p = loop.planner
    if fit_focus_s > 0:
        assert p.stage == Stage.DONE, p.reason
        assert p.gate_events[-1]["ok"] and p.gate_events[-1]["fit_axes"] >= 2
        assert np.degrees(angle_between_axes(-KIN.forward(loop.q)[:3, 2], loop.T_bt[:3, 2])) < 1.0
    else:
        assert p.stage == Stage.ABORTED and "axis network alone" in p.reason, p.reason


def test_the_gate_waits_for_tep_detections_captured_since_the_tip_came_onto_the_ray():
    """A detection is a latency old: taken while the tip still moved onto the ray, it puts the TEP
    beside the seen tip and fails the gate's tip check. The approach holds the gate until
    ``gate.tip_frames`` detections were captured since it became aligned."""
    loop = Loop()
    p = loop.planner
    need = p.pc.gate.tip_frames
    p._aligned_since = 2.0
    px = np.array([640.0, 360.0])
    for t in (1.7, 1.8, 1.9, 2.0):          # the last one at the aligning moment itself counts
        p.estimates.recent.append((t, px, None))
    assert p._seen_since_aligned() == (need <= 1)
    for k in range(need - 1):
        p.estimates.recent.append((2.1 + 0.1 * k, px, None))
    assert p._seen_since_aligned()
    p._aligned_since = None                  # never aligned: no fresh frames
    assert not p._seen_since_aligned()


def _fit_axes_from(loop, t_s: float, bias_deg: float = 9.0) -> None:
    """The loop's oracle as a perception whose trocar-model fit gives the exact axis only on frames
    captured from ``t_s`` on (before: the axis network's, ``bias_deg`` off about the trocar's x axis)."""
    process = loop.oracle.process
    c, s = np.cos(np.radians(bias_deg)), np.sin(np.radians(bias_deg))
    R_bias = np.eye(3)
    R_bias[1:, 1:] = [[c, -s], [s, c]]

    def fitted(*args, **kwargs):
        est = process(*args, **kwargs)
        T_ct = kwargs["truth"].T_cam_trocar
        if est is not None and est.found:
            late = est.timestamp >= t_s
            est.axis_cam = T_ct[:3, 2] if late else T_ct[:3, :3] @ R_bias[:, 2]
            est.extra = {**(est.extra or {}), "axis_source": "fit" if late else "net"}
        return est

    loop.oracle.process = fitted


def _late_fit_axes_hidden_by_the_tip(**planner_settings) -> Loop:
    """The fit's axes from 1.3 s on, the TEP hidden while the tip's image covers it, the planner
    with ``planner_settings``, run to the end (at most 40 s)."""
    cfg = DockConfig()
    cfg.planner.axis_fit_min = 2
    for key, value in planner_settings.items():
        setattr(cfg.planner, key, value)
    loop = Loop(cfg)
    loop.planner = StagedPlanner(cfg, KIN, CAM, T_TOOL_CAM, GEO.trocar, fits_trocar=True)
    _fit_axes_from(loop, 1.3)
    _hidden_by_the_tip(loop)
    loop.run_until(Stage.DONE, max_s=40.0)
    return loop


@pytest.mark.parametrize("turn_standoff", [True, False])
def test_align_xy_keeps_the_tip_beside_the_ray_while_the_tool_still_turns_onto_a_new_axis(turn_standoff):
    """The fit's axes arrive late in align-xy (the window's axis jumps 9 deg): the tip, reaching the
    ray while the tool still turns, hides the TEP with the axis unaligned (no blind finish), so the
    planner waits on a loss it caused (renders: 'trocar lost in align_xy'). With
    ``planner.turn_standoff`` the tip stays beside the ray until the axis is aligned, then docks on
    the fitted axis."""
    loop = _late_fit_axes_hidden_by_the_tip(turn_standoff=turn_standoff)
    p = loop.planner
    if turn_standoff:
        assert p.stage == Stage.DONE, p.reason
        assert np.degrees(angle_between_axes(-KIN.forward(loop.q)[:3, 2], loop.T_bt[:3, 2])) < 1.0
    else:
        assert p.stage == Stage.ABORTED and "lost" in p.reason, p.reason


@pytest.mark.parametrize("lost_retreat_s", [0.5, 0.0])
def test_a_loss_the_tip_caused_short_of_the_ray_retreats_and_acquires_afresh(lost_retreat_s):
    """The same loss (the tip hides the TEP while the tool still turns onto the fit's late axis):
    held still it lasts to the abort; with ``planner.lost_retreat_s`` the planner backs off along
    the tool axis after that long (the TEP's image leaves the tip's), acquires afresh (a gate retry),
    aligns on the fit's axis and docks."""
    loop = _late_fit_axes_hidden_by_the_tip(lost_retreat_s=lost_retreat_s)
    p = loop.planner
    if lost_retreat_s:
        assert p.stage == Stage.DONE and p.gate_failures == 1, p.reason
        assert Stage.RETREAT in loop.transitions and loop.transitions.count(Stage.ACQUIRE) == 2
        assert np.degrees(angle_between_axes(-KIN.forward(loop.q)[:3, 2], loop.T_bt[:3, 2])) < 1.0
    else:
        assert p.stage == Stage.ABORTED and "lost" in p.reason and Stage.RETREAT not in loop.transitions, p.reason


@pytest.mark.parametrize("start_s, first_failure",
                         [(2.0, "jumped to another target"), (2.55, "instrument tip is seen")])
@pytest.mark.parametrize("target_switch", [True, False])
def test_a_look_alike_appearing_mid_approach_is_never_docked_on(target_switch, start_s, first_failure):
    """From ``start_s`` (the approach) the perception reports a look-alike 3 mm beside the trocar,
    with the hub and the rays one would show (a phantom: nothing in one view tells it from a
    trocar). The rays jump away from the estimate the planner followed (from 2.0 s: the estimate
    restarts; from 2.55 s: the gate's tip check sees the detections away from the tip first): with
    ``gate.target_switch`` it retreats, re-acquires the look-alike 2.7 mm (across the ray) from the
    TEP it followed, and ends the docking with a commanded stop after backing off; without, the
    tool is inserted on the look-alike, beside the trocar."""
    cfg = DockConfig()
    cfg.planner.gate.target_switch = target_switch
    loop = Loop(cfg)
    loop.oracle.inject(WrongPerception(tep_bias_mm=3.0, direction_rad=0.7, phantom=True, start_s=start_s))
    loop.run_until(Stage.DONE, max_s=60.0)
    p = loop.planner
    tip_to_tep = float(np.linalg.norm(KIN.forward(loop.q)[:3, 3] - loop.T_bt[:3, 3]))
    if target_switch:
        assert p.stage == Stage.ABORTED and Stage.INSERT not in loop.transitions
        assert "seen in two places" in p.reason, p.reason
        assert first_failure in p.gate_events[0]["reason"], p.gate_events[0]
        assert tip_to_tep > 5.0                     # backed off along the tool axis
        assert [loop.step().command.kind for _ in range(3)][0] in ("stop", "hold")
    else:
        assert p.stage == Stage.DONE and tip_to_tep > 2.5   # inserted beside the trocar
