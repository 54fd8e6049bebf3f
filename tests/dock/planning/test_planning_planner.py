"""Planner units: the adaptive gain, each stage's convergence, pause/resume on loss, aborts, the
depth's parallax and bias handling (the gate and the focus holds: test_planning_planner_gate.py).

The robot here is an ideal integrator of the commanded joint velocities (no safety layer):
the planner is pure computation, so its stages can be tested in isolation
(``planning_loop.Loop``).
"""

import numpy as np
import pytest

from colibri_core.rotations import angle_between_axes
from colibri_core.transforms import invert_T, make_T
from colibri_dock.config import DockConfig
from colibri_dock.planning import Stage, adaptive_gain
from tests.dock.planning.planning_loop import CAM, KIN, T_TOOL_CAM, Loop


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


@pytest.mark.parametrize("sources, ray_std, depth_mode, expect_mm", [
    (False, 0.4, "fused", 0.5),    # 2 x the fused std
    (True, 0.4, "fused", 0.9),     # the rays put the TEP 0.9 mm nearer than the fused estimate
    (True, 1.5, "fused", 0.5),     # ... rays too uncertain to count; the hub is deeper: the std's margin
    (True, 0.4, "ray", 0.9),       # the hub distrusted (ray mode): the rays alone
])
def test_the_depth_margin_covers_a_depth_source_that_puts_the_tep_nearer(sources, ray_std, depth_mode, expect_mm):
    """Render 2031/4: a hub size biased by a wrong axis pulled the fused TEP 0.9 mm deep at a 0.25 mm
    std while the rays were right; 2 stds short of it the tip crossed the entry plane before the gate.
    With ``planner.depth_margin_sources`` the tip keeps as far short as the rays (once certain) or the
    hub (unless distrusted) put the TEP nearer."""
    from types import SimpleNamespace

    from colibri_core.schemas import load_trocar_config
    from colibri_dock.planning import StagedPlanner

    cfg = DockConfig()
    cfg.planner.depth_margin_sources = sources
    planner = StagedPlanner(cfg, KIN, CAM, T_TOOL_CAM, load_trocar_config().trocar)
    ray_dir = np.array([0.0, 0.0, 1.0])
    fused = np.array([1.0, 2.0, 50.0])
    planner.estimates.points = SimpleNamespace(
        newest_ray=ray_dir,
        ray_only=lambda: SimpleNamespace(point=fused - 0.9 * ray_dir, along_std_mm=ray_std),
        hub_only=lambda: (fused + 0.5 * ray_dir, 0.4, 12))
    planner.estimates.depth_mode = depth_mode
    assert np.isclose(planner.estimates.depth_margin(SimpleNamespace(point=fused, along_std_mm=0.25)), expect_mm)
