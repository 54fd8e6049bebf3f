"""Planner units: the adaptive gain, each stage's convergence, pause/resume on loss, aborts.

The robot here is an ideal integrator of the commanded joint velocities (no safety layer):
the planner is pure computation, so its stages can be tested in isolation.
"""

import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.kinematics import Kinematics
from colibri_core.rotations import angle_between_axes
from colibri_core.schemas import load_trocar_config
from colibri_core.transforms import invert_T, load_transform_yaml, make_T
from colibri_dock.config import DockConfig
from colibri_dock.perception.base import FrameTruth
from colibri_dock.perception.oracle import OraclePerception, WrongPerception
from colibri_dock.planning import Stage, StagedPlanner, adaptive_gain

CAM = CameraModel.from_yaml(default_config_path("camera.yaml"))
GEO = load_trocar_config()
KIN = Kinematics()
T_TOOL_CAM = load_transform_yaml(default_config_path("hand_eye.yaml"))


def _world(axis_off_deg=10.0, dist=10.0):
    """A trocar at (1, -1, 10) with axis ~ -Z; the tool 'dist' mm back, axis tilted."""
    axis = np.array([0.1, -0.05, -1.0])
    axis /= np.linalg.norm(axis)
    T_bt = make_T(np.eye(3), [1.0, -1.0, 10.0])
    from colibri_core.rotations import rotation_from_axis

    T_bt[:3, :3] = rotation_from_axis(axis)
    tip = T_bt[:3, 3] + axis * dist + np.array([0.8, 0.5, 0.0])
    from scipy.spatial.transform import Rotation

    d = Rotation.from_rotvec(np.array([1.0, 0.0, 0.0]) * np.deg2rad(axis_off_deg)).apply(-axis)
    T = make_T(np.eye(3), tip)
    T[:3, 2] = d
    return T_bt, KIN.inverse(T)


class Loop:
    """Ideal robot + oracle perception + planner, stepped at the control rate."""

    def __init__(self, cfg=None, axis_off_deg=10.0, T_calib=None):
        self.cfg = cfg or DockConfig()
        self.T_bt, self.q = _world(axis_off_deg)
        self.planner = StagedPlanner(self.cfg, KIN, CAM, T_TOOL_CAM if T_calib is None else T_calib, GEO.trocar)
        self.oracle = OraclePerception(CAM, GEO.trocar)
        self.dt = 1.0 / self.cfg.control.rate_hz
        self.t = 0.0
        self.move_target = None
        self.transitions = [self.planner.stage]
        self.hidden = False
        self.frozen = False

    def step(self):
        T_cam = KIN.forward(self.q) @ T_TOOL_CAM
        est = None
        if not self.hidden:
            est = self.oracle.process(truth=FrameTruth(self.t, invert_T(T_cam) @ self.T_bt,
                                                       T_cam_tool=invert_T(T_TOOL_CAM)))
        st = self.planner.step(self.t, self.q, est)
        cmd = st.command
        if not self.frozen:
            if cmd.kind == "velocity":
                self.move_target = None
                self.q = self.q + np.asarray(cmd.qdot) * self.dt
            elif cmd.kind == "move":
                self.move_target = np.asarray(cmd.q_target)
            elif cmd.kind == "stop":
                self.move_target = None
            if self.move_target is not None:
                dq = self.move_target - self.q
                step = np.clip(dq, -KIN.v_max * self.dt, KIN.v_max * self.dt)
                self.q = self.q + step
        self.t += self.dt
        if self.planner.stage != self.transitions[-1]:
            self.transitions.append(self.planner.stage)
        return st

    def run_until(self, stage=None, max_s=30.0, predicate=None):
        t_end = self.t + max_s
        while self.t < t_end:
            st = self.step()
            if stage is not None and self.planner.stage == stage:
                return st
            if predicate is not None and predicate(st):
                return st
            if st.finished:
                return st
        return None

    def tip_and_axis(self):
        T = KIN.forward(self.q)
        return T[:3, 3], T[:3, 2]


def test_adaptive_gain_is_vispy():
    l0, linf, slope = 8.0, 2.0, 30.0
    assert adaptive_gain(0.0, l0, linf, slope) == pytest.approx(l0)
    assert adaptive_gain(1e6, l0, linf, slope) == pytest.approx(linf)
    h = 1e-6
    deriv = (adaptive_gain(h, l0, linf, slope) - adaptive_gain(0.0, l0, linf, slope)) / h
    assert deriv == pytest.approx(-slope, rel=1e-3)
    xs = np.linspace(0, 5, 50)
    assert np.all(np.diff(adaptive_gain(xs, l0, linf, slope)) < 0)  # monotone from l0 down to linf


def test_stages_converge_in_order_and_dock():
    loop = Loop()
    pc = loop.cfg.planner
    st = loop.run_until(Stage.ALIGN_XY)
    assert st is not None
    # align-axis done: tool +Z anti-parallel to the trocar axis within the tolerance
    _, d = loop.tip_and_axis()
    assert angle_between_axes(d, -loop.T_bt[:3, 2]) < pc.axis_tol_rad + 1e-3
    loop.run_until(Stage.APPROACH)
    # align-xy done: the tip on the camera->TEP ray
    tip, d = loop.tip_and_axis()
    c = (KIN.forward(loop.q) @ T_TOOL_CAM)[:3, 3]
    ray = loop.T_bt[:3, 3] - c
    ray /= np.linalg.norm(ray)
    w = tip - c
    assert np.linalg.norm(w - (w @ ray) * ray) < pc.xy_tol_mm + 0.02
    loop.run_until(Stage.INSERT)
    tip, d = loop.tip_and_axis()
    assert np.linalg.norm(tip - loop.T_bt[:3, 3]) < 0.1  # at the TEP
    assert angle_between_axes(d, -loop.T_bt[:3, 2]) < pc.approach_axis_tol_rad + 1e-3
    q_before = loop.q.copy()
    st = loop.run_until(Stage.DONE)
    assert loop.planner.stage == Stage.DONE and st.finished
    assert loop.transitions == [Stage.ACQUIRE, Stage.ALIGN_AXIS, Stage.ALIGN_XY, Stage.APPROACH, Stage.INSERT,
                                Stage.DONE]
    # insertion is a pure tool-Z move of the configured depth
    dq = loop.q - q_before
    assert np.allclose(dq[[0, 1, 3, 4]], 0.0, atol=1e-9)
    assert dq[2] == pytest.approx(pc.insertion_depth_mm, abs=0.08)


def test_approach_keeps_tip_projection_on_tep_projection():
    loop = Loop()
    loop.run_until(Stage.APPROACH)
    worst = 0.0
    while loop.planner.stage == Stage.APPROACH:
        loop.step()
        T_cam = KIN.forward(loop.q) @ T_TOOL_CAM
        tep_px = CAM.project_T(invert_T(T_cam), loop.T_bt[:3, 3])[0]
        tip_px = CAM.project_T(invert_T(T_cam), KIN.forward(loop.q)[:3, 3])[0]
        worst = max(worst, float(np.linalg.norm(tep_px - tip_px)))
    assert loop.planner.stage == Stage.INSERT
    assert worst < 15.0  # px; starts under xy_tol (0.3 mm ~ 12 px at 45 mm) and only shrinks


def test_pause_when_lost_and_resume_after_good_frames():
    cfg = DockConfig()
    cfg.planner.blind_finish_mm = 0.0   # on the ray a lost TEP is the tip hiding it (the blind finish's test)
    loop = Loop(cfg)
    loop.run_until(Stage.APPROACH)
    loop.hidden = True
    for _ in range(int(0.5 / loop.dt)):
        st = loop.step()
    assert st.paused and loop.planner.paused
    assert st.command.kind in ("stop", "hold")
    q_paused = loop.q.copy()
    loop.step()
    assert np.allclose(loop.q, q_paused)  # no motion while paused
    loop.hidden = False
    n = 0
    while loop.planner.paused:
        loop.step()
        n += 1
    assert n >= loop.cfg.planner.resume_frames
    assert loop.planner.pauses == 1
    assert loop.run_until(Stage.DONE) is not None and loop.planner.stage == Stage.DONE


def test_abort_after_lost_too_long_commands_stop():
    loop = Loop()
    loop.run_until(Stage.ALIGN_XY)
    loop.hidden = True
    st = loop.run_until(max_s=loop.cfg.planner.abort_lost_s + 1.0)
    assert st.finished and loop.planner.stage == Stage.ABORTED
    assert "lost" in loop.planner.reason
    cmds = [loop.step().command.kind for _ in range(3)]
    assert "velocity" not in cmds and "move" not in cmds


def test_acquire_timeout_aborts():
    loop = Loop()
    loop.hidden = True
    st = loop.run_until(max_s=loop.cfg.planner.timeouts.acquire_s + 1.0)
    assert loop.planner.stage == Stage.ABORTED and "acquire timed out" in loop.planner.reason
    assert st.command.kind in ("stop", "hold")


def test_stage_timeout_when_robot_does_not_move():
    loop = Loop(axis_off_deg=15.0)
    loop.run_until(Stage.ALIGN_AXIS)
    loop.frozen = True  # commands are ignored: alignment cannot converge
    loop.run_until(max_s=loop.cfg.planner.timeouts.align_axis_s + 1.0)
    assert loop.planner.stage == Stage.ABORTED and "align_axis timed out" in loop.planner.reason


def test_commands_respect_velocity_and_acceleration_limits():
    loop = Loop(axis_off_deg=20.0)
    prev = np.zeros(5)
    while loop.planner.stage not in (Stage.INSERT, Stage.DONE, Stage.ABORTED):
        st = loop.step()
        if st.command.kind == "velocity":
            qd = np.asarray(st.command.qdot)
            assert np.all(np.abs(qd) <= loop.planner.v_limit + 1e-9)
            assert np.all(np.abs(qd - prev) <= loop.planner.a_limit * loop.dt + 1e-9)
            prev = qd
        else:
            prev = np.zeros(5)
    assert loop.planner.stage == Stage.INSERT


def test_operator_hold_stops_motion_and_freezes_stage_clock():
    loop = Loop()
    loop.run_until(Stage.ALIGN_AXIS)
    t_stage = loop.planner._stage_time
    for _ in range(20):
        st = loop.planner.step(loop.t, loop.q, None, hold=True)
        loop.t += loop.dt
        assert st.command.kind in ("stop", "hold")
    assert loop.planner._stage_time == t_stage and loop.planner.stage == Stage.ALIGN_AXIS
    assert loop.run_until(Stage.DONE) is not None and loop.planner.stage == Stage.DONE


def _distance_to_tep(loop):
    tip, _ = loop.tip_and_axis()
    return float(np.linalg.norm(tip - loop.T_bt[:3, 3]))


@pytest.mark.parametrize("overlap", [True, False])
def test_overlapped_alignment_approaches_while_aligning_but_keeps_the_standoff(overlap):
    cfg = DockConfig()
    cfg.planner.overlap_approach = overlap
    loop = Loop(cfg)
    d0 = None
    closest = np.inf
    while loop.planner.stage in (Stage.ACQUIRE, Stage.ALIGN_AXIS, Stage.ALIGN_XY) and loop.t < 10.0:
        if loop.planner.stage == Stage.ALIGN_AXIS and d0 is None:
            d0 = _distance_to_tep(loop)
        loop.step()
        if loop.planner.stage in (Stage.ALIGN_AXIS, Stage.ALIGN_XY):
            closest = min(closest, _distance_to_tep(loop))
    assert loop.planner.stage == Stage.APPROACH
    if overlap:
        assert closest < d0 - 1.5                        # it travelled towards the TEP while aligning ...
        assert closest > cfg.planner.overlap_standoff_mm  # ... but not into the standoff
    else:
        assert closest > d0 - 0.5                        # staged: the approach starts from afar
    st = loop.run_until(Stage.DONE)
    assert st is not None and loop.planner.stage == Stage.DONE


def test_ray_only_depth_waits_for_parallax_before_the_approach():
    cfg = DockConfig()
    cfg.depth.mode = "ray"
    loop = Loop(cfg)
    st = loop.run_until(Stage.APPROACH, max_s=15.0)
    assert st is not None and loop.planner.stage == Stage.APPROACH
    assert loop.planner.points.estimate.along_std_mm <= cfg.depth.max_along_std_mm
    loop.run_until(Stage.INSERT)
    assert _distance_to_tep(loop) < 0.15  # the triangulated depth put the tip at the TEP


def _commands_from(loop, stage, until=Stage.DONE, max_s=20.0):
    """(stage, command) of every cycle from ``stage`` on until ``until`` (or finished)."""
    loop.run_until(stage)
    out = []
    t_end = loop.t + max_s
    while loop.t < t_end:
        st = loop.step()
        out.append((loop.planner.stage, st.command))
        if loop.planner.stage == until or st.finished:
            break
    return out


def test_pass_through_crosses_the_tep_into_the_insertion_without_stopping():
    loop = Loop()
    pc = loop.cfg.planner
    assert pc.pass_through
    cmds = _commands_from(loop, Stage.APPROACH)
    assert loop.planner.stage == Stage.DONE
    kinds = [c.kind for s, c in cmds if s in (Stage.APPROACH, Stage.INSERT)]
    assert "stop" not in kinds and "move" not in kinds  # no halt at the TEP
    insert = [c for s, c in cmds if s == Stage.INSERT and c.kind == "velocity"]
    assert insert, "the insertion runs on velocity commands"
    assert insert[0].reference is not None and insert[0].perception_time is None
    # after the blend from the approach direction: only the tool-Z joint moves, at v_insert at most
    settled = [np.asarray(c.qdot) for c in insert[3:]]
    assert all(np.allclose(qd[[0, 1, 3, 4]], 0.0, atol=1e-9) for qd in settled)
    assert max(qd[2] for qd in settled) == pytest.approx(pc.v_insert_mm_s, rel=1e-6)
    # the tip reached the TEP still moving (>= half the near speed)
    first_insert = next(c for s, c in cmds if s == Stage.INSERT)
    assert np.linalg.norm(np.asarray(first_insert.qdot)[:3]) > 0.5 * pc.v_near_mm_s


def test_without_pass_through_the_tip_stops_at_the_tep_then_moves_in():
    cfg = DockConfig()
    cfg.planner.pass_through = False
    loop = Loop(cfg)
    cmds = _commands_from(loop, Stage.APPROACH)
    assert loop.planner.stage == Stage.DONE
    kinds = [c.kind for s, c in cmds if s == Stage.INSERT]
    assert kinds[0] == "stop" and "move" in kinds


def test_no_pass_through_while_misaligned():
    cfg = DockConfig()
    cfg.planner.axis_tol_rad = np.deg2rad(17.0)   # the alignment stages pass with the 10 deg error ...
    cfg.planner.w_max_rad_s = 1e-4                # ... which the tool can hardly reduce
    cfg.planner.timeouts.approach_s = 3.0
    loop = Loop(cfg)
    loop.run_until(Stage.APPROACH)
    st = loop.run_until(max_s=10.0)
    assert loop.planner.stage == Stage.ABORTED and "approach timed out" in loop.planner.reason
    assert st.command.kind == "stop"
    tip, d = loop.tip_and_axis()
    depth_past_entry = float((tip - loop.T_bt[:3, 3]) @ d)
    assert depth_past_entry < 0.06   # it waited at the TEP instead of crossing into the trocar


def test_unreachable_trocar_aborts_before_the_approach_with_a_reason():
    loop = Loop()
    a = 0.6  # the docked tool would need tilt a = 0.6 rad, beyond the +-0.5 rad travel
    d = np.array([0.0, -np.sin(a), np.cos(a)])
    from colibri_core.rotations import rotation_from_axis

    loop.T_bt[:3, :3] = rotation_from_axis(-d)
    tip0 = loop.T_bt[:3, 3] - d * 10.0
    T = make_T(np.eye(3), tip0)
    T[:3, 2] = d
    loop.q = KIN.inverse(T)
    assert loop.planner.unreachable_reason(loop.T_bt[:3, 3], loop.T_bt[:3, 2]) is not None
    st = loop.run_until(max_s=5.0)
    assert loop.planner.stage == Stage.ABORTED and "out of reach" in loop.planner.reason
    assert "axis a" in loop.planner.reason
    assert st.command.kind == "stop" and Stage.APPROACH not in loop.transitions
    tip, _ = loop.tip_and_axis()
    # stopped soon after acquiring (10 rays behind the estimate, 10 confirming cycles), far from the TEP
    assert loop.t < 1.5 and np.linalg.norm(tip - tip0) < 3.0
    # the nominal world is reachable
    ok = Loop()
    assert ok.planner.unreachable_reason(ok.T_bt[:3, 3], ok.T_bt[:3, 2]) is None


def _approach_entry_std(cfg):
    loop = Loop(cfg)
    st = loop.run_until(Stage.APPROACH, max_s=15.0)
    assert st is not None and loop.planner.stage == Stage.APPROACH
    return loop.planner.points.estimate.along_std_mm, loop.planner._probe_sign


def test_fused_mode_probes_for_parallax_only_when_asked():
    default_std, default_sign = _approach_entry_std(DockConfig())
    cfg = DockConfig()
    cfg.depth.max_along_std_fused_mm = 0.5 * default_std
    probed_std, probed_sign = _approach_entry_std(cfg)
    assert default_sign == 1.0                               # default (0): no sideways probe ...
    assert probed_sign == -1.0                               # ... asked: at least one probe
    assert probed_std <= cfg.depth.max_along_std_fused_mm < default_std


class _BiasedHubLoop(Loop):
    """The hub looks ``scale`` x larger than it is: the fused depth comes out short."""

    def __init__(self, cfg, scale):
        super().__init__(cfg)
        process = self.oracle.process

        def biased(**kw):
            e = process(**kw)
            if e is not None and e.hub_major_px is not None:
                e.hub_major_px *= scale
            return e

        self.oracle.process = biased


def _lateral_at_entry(cfg, scale):
    loop = _BiasedHubLoop(cfg, scale)
    prev = None
    while loop.t < 20.0:
        loop.step()
        tip, _ = loop.tip_and_axis()
        z = float((tip - loop.T_bt[:3, 3]) @ loop.T_bt[:3, 2])   # height above the entry plane
        if prev is not None and prev[1] > 0 >= z:
            w = prev[1] / (prev[1] - z)
            cross = prev[0] + w * (tip - prev[0]) - loop.T_bt[:3, 3]
            return float(np.linalg.norm(cross - (cross @ loop.T_bt[:3, 2]) * loop.T_bt[:3, 2]))
        prev = (tip, z)
    raise AssertionError("never crossed the entry plane")


def test_biased_hub_depth_the_bias_floor_and_the_overshoot_keep_the_entry_on_target():
    """A hub that looks larger than it is makes the fused depth short; switching to the tool-Z
    insertion short of the true TEP turns that into a lateral error e sin(theta). (The fusion
    alone: the pre-insertion gate, which refuses these biases, is off here.)"""
    independent = DockConfig()                  # round-2 fusion: every hub depth independent
    independent.depth.hub_bias_rel_sigma = 0.0
    independent.planner.pass_through_overshoot_sigma = 0.0
    floor_only = DockConfig()                   # the bias floor, no overshoot
    floor_only.planner.pass_through_overshoot_sigma = 0.0
    default = DockConfig()                      # the floor + 2 depth stds (<= 0.3 mm) on the ray past the estimate
    for cfg in (independent, floor_only, default):
        cfg.planner.gate.enabled = False
    assert _lateral_at_entry(default, 1.0) < 0.02                               # no bias: exact
    assert _lateral_at_entry(independent, 1.04) > 0.15                          # a 4 % bias: trusted, a near miss
    assert _lateral_at_entry(floor_only, 1.04) < 0.05                           # the rays outweigh it
    lat_floor, lat_default = _lateral_at_entry(floor_only, 1.15), _lateral_at_entry(default, 1.15)
    assert lat_floor > 0.04 and lat_default < 0.5 * lat_floor                   # a 15 % bias: the overshoot helps


# ---------------------------------------------------------------------- the pre-insertion gate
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
    loop.T_bt, loop.q = _world(10.0, dist=14.0)        # the tip 14 mm out: the hub focuses late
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
