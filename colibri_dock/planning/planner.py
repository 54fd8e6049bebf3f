"""The staged docking planner (the paper's Trajectory Planning, hummingbird-inspired).

Stages: ``acquire`` (enough good frames) -> ``align_axis`` (rotate about the tip until tool +Z
is anti-parallel to the estimated trocar axis) -> ``align_xy`` (translate in the tool's XY
plane until the tip lies on the camera->TEP ray) -> ``approach`` (move along that ray with
ViSP's adaptive gain, speed capped, correcting the tip's offset from the ray and the axis every
frame, so the tip's projection stays on the TEP's projection and small trocar motion is
followed) -> ``insert`` (a pure tool-Z move to the configured depth) -> ``done``. Before the tip
goes the last ``near_mm`` to the TEP, the pre-insertion gate (:mod:`colibri_dock.planning.gate`) checks
that the estimate agrees with itself across the views; if not: ``retreat`` along the tool axis and
``acquire`` afresh (``planner.gate.max_retries``, then abort).

Each perception estimate is placed in the robot base frame by
:class:`~colibri_dock.planning.intake.BaseFrameEstimates` (joints at the frame's capture time; the
hand-eye ``T_tool_cam`` tip-corrected while aligning, ``planner.tip``); the TEP's 3D position
comes from :class:`~colibri_dock.planning.fusion.TepPointEstimator` (ray triangulation and/or the
monocular hub depth). The planner is pure computation: ``step``
returns a :class:`Command` for the caller to send through the safety layer; it never touches
the robot itself, so the same planner runs in the simulation and on the rig.

The file is one class, :class:`StagedPlanner`, in sections marked by ``# ----`` rules, in the order a
cycle uses them: state; what the planner knows (views, points, hand-eye); motion (servo, acceleration
and speed caps); the steps' shapes (``_running`` / ``_stopped`` / ``_finished`` / ``_aborted``); the
cycle (``step`` -> ``_dispatch``); the stages (one ``_step_<stage>`` handler each); the retreat;
reachability; the insertion; helpers. The gate's state and decisions (its verdicts, the depth
confirmation, the focus holds, the retreat's target and the retries) are
:class:`~colibri_dock.planning.gate_flow.GateFlow`'s.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from colibri_core.camera import CameraModel, CameraOptics
from colibri_core.kinematics import Kinematics
from colibri_core.rotations import angle_between_axes
from colibri_core.schemas import TrocarGeometry
from colibri_core.transforms import make_T
from colibri_dock.config import DockConfig
from colibri_dock.perception.base import Estimate
from colibri_dock.planning.fusion import PointEstimate
from colibri_dock.planning.gate import InsertionGate
from colibri_dock.planning.gate_flow import GateFailure, GateFlow
from colibri_dock.planning.intake import TIP_STAGES, BaseFrameEstimates
from colibri_dock.planning.limits import PlannerLimits, docked_q, range_clip, range_scale, unreachable_reason
from colibri_dock.planning.types import MOTION_STAGES, Command, PlanStep, Stage, adaptive_gain, rotate_towards

__all__ = ["MOTION_STAGES", "TIP_STAGES", "Command", "PlanStep", "Stage", "StagedPlanner", "adaptive_gain"]

# each stage's entry in planner.timeouts
_TIMEOUTS = {Stage.ACQUIRE: "acquire_s", Stage.ALIGN_AXIS: "align_axis_s", Stage.ALIGN_XY: "align_xy_s",
             Stage.APPROACH: "approach_s", Stage.INSERT: "insert_s", Stage.RETREAT: "retreat_s"}


class _Cycle(NamedTuple):
    """What a stage handler works on: the time, the joints, the tip ``p`` and the tool axis ``d`` (base
    frame), the trocar axis and the TEP estimate, the tool axis to turn to (``-axis``), the telemetry."""

    now: float
    q: np.ndarray
    p: np.ndarray
    d: np.ndarray
    axis: np.ndarray | None
    tep_est: PointEstimate | None
    d_target: np.ndarray | None
    tel: dict


class StagedPlanner:
    """``step(now, q, estimate) -> PlanStep`` once per control cycle.

    ``T_tool_cam`` is the *calibrated* hand-eye transform (the simulation's truth may differ);
    with ``planner.tip`` enabled it is corrected from the instrument tip seen in the images
    (:mod:`colibri_dock.planning.tip_correction`) and ``self.T_tool_cam`` is the corrected one.
    ``limits`` (:class:`~colibri_dock.planning.limits.PlannerLimits`: joint velocity and acceleration
    caps, tip speed, joint range; default: the kinematics' limits x 0.9) keep the commands inside
    what the safety layer accepts (:meth:`PlannerLimits.from_safety`). ``optics`` (the camera file's
    lens, :class:`~colibri_core.camera.CameraOptics`; None: none known) tells how near the camera
    must come for a hub the depth of field blurred (``planner.hub_focus_blur_px``). ``fits_trocar``:
    the perception labels the trocar-model fit's axes (the gate's ``min_fit_axes`` check applies).
    """

    REACH_MIN_RAYS = 10   # rays behind an estimate before its reachability counts
    REACH_CONFIRM = 10    # consecutive out-of-reach verdicts that abort while aligning

    def __init__(self, config: DockConfig, kinematics: Kinematics, camera: CameraModel,
                 T_tool_cam: np.ndarray, trocar: TrocarGeometry, limits: PlannerLimits | None = None,
                 optics: CameraOptics | None = None, fits_trocar: bool = False) -> None:
        self.cfg = config
        self.pc = config.planner
        self.kin = kinematics
        self.camera = camera
        # where the lens images the TEP sharp enough for a hub size (the pending hub's hold; None: no optics)
        blur = self.pc.hub_focus_blur_px
        self.sharp_far_mm = optics.sharp_far_mm(camera, blur) if optics is not None and blur > 0 else None
        self.T_tool_cam_calibrated = np.asarray(T_tool_cam, float)
        self.trocar = trocar
        self.dt = 1.0 / config.control.rate_hz
        self.limits = limits if limits is not None else PlannerLimits.from_kinematics(kinematics)
        self.v_limit, self.a_limit = self.limits.v_limit, self.limits.a_limit
        self.rest_dt_s = self.limits.rest_dt_s  # the safety layer counts a start from rest over this time
        tip_cap = self.limits.tip_speed_max
        self.v_tip_max = min(self.pc.v_max_mm_s, tip_cap) if tip_cap else self.pc.v_max_mm_s
        self.ttl_s = config.control.velocity_ttl_s
        self.q_lo, self.q_hi = self.limits.q_lo, self.limits.q_hi   # the docked + inserted pose's joint range
        self.fits_trocar = fits_trocar   # the perception labels the trocar-model fit's axes (the gate's fit check)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        self.estimates = BaseFrameEstimates(self.cfg, self.kin, self.camera, self.T_tool_cam_calibrated, self.trocar)
        self._acquire_t0: float | None = None    # first ACQUIRE cycle not on operator hold
        self.stage = Stage.ACQUIRE
        self.paused = False
        self.reason = ""
        self._good_streak = 0
        self._last_good_t: float | None = None
        self._last_perception_t: float | None = None
        self._lost_since: float | None = None
        self._stage_time = 0.0
        self._last_now: float | None = None
        self._dt_real = 0.0
        self._last_vel_t: float | None = None
        self._settle = 0
        self._qdot_prev = np.zeros(5)
        self._hold_tip: np.ndarray | None = None
        self._probe: np.ndarray | None = None
        self._probe_sign = 1.0
        self._probe_for_gate = False   # the probe is for the gate's depth check only (ends when it can confirm)
        self._insert_target: np.ndarray | None = None
        self._insert_reference: dict | None = None
        self._insert_sent = False
        self._aligned = 0
        self._aligned_since: float | None = None   # when the approach last became aligned (the gate's fresh frames)
        self._remaining_mm = np.inf   # the approach's last remaining distance to the TEP ...
        self._on_ray = False          # ... and whether the tip was on the ray and the axis aligned (align tolerances)
        self._blind = False           # approaching on the base-frame estimate while the tool hides the TEP
        self._unreachable = 0
        self._stop_sent = False
        self.pauses = 0
        self.stage_times: dict[str, float] = {}
        self.t_start: float | None = None
        gate = InsertionGate(self.pc.gate, self.fits_trocar) if self.pc.gate.enabled else None
        self.gate_flow = GateFlow(self.pc, gate, self.kin, self.limits, self.sharp_far_mm)

    @property
    def gate(self) -> InsertionGate | None:
        """The pre-insertion gate (None: ``planner.gate.enabled`` off)."""
        return self.gate_flow.gate

    @property
    def gate_events(self) -> list[dict]:
        """Every gate verdict (t, ok, reason, what it measured): the sim's per-trial ``gate``."""
        return self.gate_flow.events

    @property
    def gate_failures(self) -> int:
        return self.gate_flow.failures

    # ------------------------------------------------------------------ what the planner knows
    # (BaseFrameEstimates: the estimates in the base frame, the hand-eye and its tip correction)
    def q_at(self, t: float) -> np.ndarray:
        return self.estimates.q_at(t)

    def T_base_cam(self, q: np.ndarray) -> np.ndarray:
        return self.estimates.T_base_cam(q)

    @property
    def T_tool_cam(self) -> np.ndarray:
        """The hand-eye in use (the calibrated one, tip-corrected while aligning)."""
        return self.estimates.T_tool_cam

    @property
    def tip(self):
        """The :class:`~colibri_dock.planning.tip_correction.TipCorrector` (None: ``planner.tip`` off)."""
        return self.estimates.tip

    @property
    def points(self):
        return self.estimates.points

    @property
    def axis_base(self) -> np.ndarray | None:
        return self.estimates.axis_base

    @property
    def tep_base(self) -> np.ndarray | None:
        return self.estimates.tep_base

    @property
    def hub_depths(self) -> int:
        return self.estimates.hub_depths

    @property
    def rejected_frames(self) -> int:
        return self.estimates.rejected_frames

    @property
    def hand_eye_revision(self) -> int:
        return self.estimates.hand_eye_revision

    @property
    def hand_eye_stage(self) -> str | None:
        """The stage in which the tip last corrected ``T_tool_cam`` (None: never)."""
        return self.estimates.hand_eye_stage

    def hand_eye_event(self) -> dict:
        """What a log records when the tip correction changed ``T_tool_cam``."""
        return self.estimates.hand_eye_event()

    @property
    def wants_tip(self) -> bool:
        """Tip sightings still change something (the corrector is on, not frozen, and the stage
        still allows a correction): the loop tells the perception (``Perception.want_tip``)."""
        return self.estimates.wants_tip(self.stage)

    def _ingest(self, est: Estimate | None, now: float) -> None:
        if est is None:
            return
        self._last_perception_t = est.timestamp
        good = self.estimates.ingest(est, now, self.stage)
        if good:
            self._good_streak += 1
            self._last_good_t = est.timestamp
        else:
            self._good_streak = 0

    # ------------------------------------------------------------------ motion
    def _servo(self, q: np.ndarray, v_lin: np.ndarray, d_target: np.ndarray | None, w_cap: float) -> np.ndarray:
        """Joint velocity for a tip velocity ``v_lin`` (mm/s, base) and a rotation of the tool
        axis towards ``d_target`` about the tip, within joint velocity / acceleration caps."""
        dt = self.dt
        T = self.kin.forward(q)
        p, d = T[:3, 3], T[:3, 2]
        d_next = d
        if d_target is not None:
            ang = float(angle_between_axes(d, d_target))
            w = min(w_cap, self.pc.gain_rot * ang)
            d_next = rotate_towards(d, d_target, min(w * dt, ang))
        p_next = p + np.asarray(v_lin, float) * dt
        T_next = make_T(np.eye(3), p_next)
        T_next[:3, 2] = d_next
        qdot = (self.kin.inverse(T_next) - q) / dt
        # joint velocity cap and the joint range (uniform scaling keeps the Cartesian direction; at a
        # soft limit the motion slows to a stop there, and the stage's timeout ends it)
        r = np.max(np.abs(qdot) / self.v_limit)
        if r > 1.0:
            qdot = qdot / r
        qdot = self._accel_limited(qdot * range_scale(self.limits, q, qdot, self.ttl_s))
        return range_clip(self.limits, q, qdot, self.ttl_s)   # where the acceleration caps undid the scale

    def _accel_limited(self, qdot: np.ndarray) -> np.ndarray:
        """``qdot`` with its change from the previous command within the acceleration caps."""
        now = self._last_now
        if self._last_vel_t is None or now > self._last_vel_t + self.ttl_s:
            self._qdot_prev = np.zeros(5)  # the previous command has expired: starting from rest
            dt_acc = self.rest_dt_s
        else:
            dt_acc = max(self.rest_dt_s, min(self.dt, now - self._last_vel_t))
        dq = qdot - self._qdot_prev
        r = np.max(np.abs(dq) / (self.a_limit * dt_acc))
        if r > 1.0:
            qdot = self._qdot_prev + dq / r
        return qdot

    def _speed(self, x: float, v_cap: float) -> float:
        """Speed towards a goal ``x`` mm away: ViSP's adaptive gain ``lambda(x) x``, capped; with
        ``decel_mm_s2`` the braking follows ``sqrt(2 a (x - x_tail))`` (a trapezoid's ramp down to
        the last ``x_tail = approach_tol_mm`` mm) where that is faster than the gain's
        exponential tail."""
        pc = self.pc
        v = adaptive_gain(x, pc.gain_zero, pc.gain_inf, pc.gain_slope) * x
        if pc.decel_mm_s2 > 0:
            v = max(v, np.sqrt(2.0 * pc.decel_mm_s2 * max(x - pc.approach_tol_mm, 0.0)))
        return float(min(v_cap, v))

    def _overlap_velocity(self, q: np.ndarray, tep_est, tel: dict, offset: np.ndarray | None = None) -> np.ndarray:
        """Tip velocity while aligning with ``overlap_approach``: towards the camera->TEP ray
        (in the tool's XY plane; or by ``offset``) plus a move along the ray that grows as the axis
        and the lateral offset converge, never closer than ``overlap_standoff_mm`` + the depth margin."""
        pc = self.pc
        p = self.kin.forward(q)[:3, 3]
        offset = self._xy_offset(q, tep_est.point) if offset is None else offset
        lateral = float(np.linalg.norm(offset))
        w = p - self.T_base_cam(q)[:3, 3]
        w_hat = w / np.linalg.norm(w)
        x = float((tep_est.point - p) @ w_hat)
        margin = self.estimates.depth_margin(tep_est)
        if not self.gate_flow.depth_ok:  # the hub depth not yet confirmed by the rays: as if it erred by its worst
            rays_room = x - margin - pc.overlap_standoff_mm
            margin += self.gate_flow.unconfirmed_hub_mm(self.estimates, q, tep_est.point, rays_room)
        room = x - margin - pc.overlap_standoff_mm
        axis_err = tel.get("axis_err_rad", np.pi)
        scale = 1.0
        if pc.overlap_axis_rad > 0:
            scale *= max(0.0, 1.0 - axis_err / pc.overlap_axis_rad)
        if pc.overlap_lateral_mm > 0:
            scale *= max(0.0, 1.0 - lateral / pc.overlap_lateral_mm)
        v_cap = self.v_tip_max if pc.use_depth_speed else pc.v_blind_mm_s
        v_along = scale * self._speed(room, v_cap) if room > 0 else 0.0
        tel.update(remaining_mm=x, lateral_mm=lateral)
        return self._velocity_to(offset) + w_hat * v_along

    def _seen_since_aligned(self) -> bool:
        """Enough TEP detections captured since the approach became aligned for the gate's tip check
        (:meth:`GateFlow.fresh_detections`)."""
        return self.gate_flow.fresh_detections(self._aligned_since, self.estimates)

    def _velocity(self, qdot: np.ndarray) -> Command:
        self._qdot_prev = qdot
        self._last_vel_t = self._last_now
        self._stop_sent = False
        return Command("velocity", qdot=qdot, perception_time=self._last_good_t)

    def _stop(self) -> Command:
        self._qdot_prev = np.zeros(5)
        self._last_vel_t = None
        if self._stop_sent:
            return Command("hold")
        self._stop_sent = True
        return Command("stop")

    def _enter(self, stage: Stage, now: float) -> None:
        if self.stage not in self.stage_times:
            self.stage_times[self.stage.value] = self._stage_time
        self.stage = stage
        self._stage_time = 0.0
        self._settle = 0
        self._probe = None

    def abort(self, reason: str) -> None:
        """Abort (e.g. on a safety violation seen by the caller); the next step commands a stop."""
        if self.stage not in (Stage.DONE, Stage.ABORTED):
            self.stage_times[self.stage.value] = self._stage_time
            self.stage = Stage.ABORTED
            self.reason = reason
            self._stop_sent = False

    def _may_go_blind(self) -> bool:
        """The TEP is lost in align-xy or the approach within ``blind_finish_mm`` of it, the tip on the
        ray and the axis within the alignment tolerances, the depth confirmed: the instrument tip, on
        the camera->TEP ray, hides the entry point (renders: 95 % of the misses had the tip within
        10 px of the TEP, none beyond 15 px). The motion goes on towards the base-frame estimate
        (which needs no new frame) instead of pausing."""
        pc = self.pc
        return (self.stage in (Stage.ALIGN_XY, Stage.APPROACH) and pc.blind_finish_mm > 0
                and self._remaining_mm < pc.blind_finish_mm and self._on_ray and self.gate_flow.depth_ok
                and not self.paused)

    def _moving_step(self, qdot: np.ndarray, tel: dict) -> PlanStep:
        """The velocity command of an aligning / approaching cycle; blind, it claims no perception time
        (it rests on the base-frame estimate, no newer frame to wait for), like the insertion."""
        cmd = self._velocity(qdot)
        if self._blind:
            cmd.perception_time = None
            tel["blind"] = True
        why = "blind: the instrument hides the TEP" if self._blind else ""
        return self._running(cmd, tel, why)

    def _converged(self, ok: bool) -> bool:
        self._settle = self._settle + 1 if ok else 0
        return self._settle >= self.pc.settle_cycles

    # ------------------------------------------------------------------ the steps' shapes
    def _running(self, command: Command, tel: dict, reason: str = "") -> PlanStep:
        """A cycle of a running stage sending ``command`` (velocity, move or hold)."""
        return PlanStep(command, self.stage, False, False, reason, tel)

    def _stopped(self, reason: str, tel: dict, paused: bool = False) -> PlanStep:
        """A commanded stop (then holds) in a stage still running: acquiring, paused, on hold."""
        return PlanStep(self._stop(), self.stage, paused, False, reason, tel)

    def _finished(self, tel: dict) -> PlanStep:
        """The stop of a finished planner (done or aborted), with its reason."""
        return PlanStep(self._stop(), self.stage, False, True, self.reason, tel)

    def _aborted(self, reason: str, tel: dict) -> PlanStep:
        """Abort for ``reason``: the finished stop."""
        self.abort(reason)
        return self._finished(tel)

    # ------------------------------------------------------------------ the cycle
    def step(self, now: float, q: np.ndarray, estimate: Estimate | None = None, hold: bool = False) -> PlanStep:
        """One control cycle. ``hold=True`` (operator enable released): perception is still
        taken in, but the planner commands a stop and its stage clocks do not run. What every stage
        shares (hold, finished, trocar lost, timeout, tip check), then the stage's ``_step_*`` handler."""
        q = np.asarray(q, float).reshape(5)
        self._begin_cycle(now, q, estimate)
        tel: dict = {}
        if hold and self.stage not in (Stage.DONE, Stage.ABORTED):
            if self.stage == Stage.INSERT:
                self._insert_sent = False  # re-send the insertion move when enabled again
            return self._stopped("operator hold", tel, paused=self.paused)
        if self.stage in (Stage.DONE, Stage.ABORTED):
            return self._finished(tel)
        if (lost := self._lost_or_paused(now, tel)) is not None:
            return self._retreat_lost(now, q, tel) if self._lost_retreat_due(now) else lost
        if not self.paused:
            self._stage_time += self._dt_real
        if (late := self._timed_out(tel)) is not None:
            return late
        cy = self._cycle(now, q, tel)
        if (bad_tip := self._check_tip(tel)) is not None:
            return bad_tip
        return self._dispatch(cy)

    def _begin_cycle(self, now: float, q: np.ndarray, estimate: Estimate | None) -> None:
        """The cycle's clocks (``_last_now``, ``_dt_real``), the joints at ``now``, the new estimate."""
        if self.t_start is None:
            self.t_start = now
        self._dt_real = 0.0 if self._last_now is None else max(0.0, now - self._last_now)
        self._last_now = now
        self.estimates.record_joints(now, q)
        self._ingest(estimate, now)

    def _lost_or_paused(self, now: float, tel: dict) -> PlanStep | None:
        """Trocar lost / pause / resume / abort: the stop while paused (the abort after
        ``abort_lost_s``), else None. Not while acquiring, nor blind (:meth:`_may_go_blind`), nor
        during the insertion (the tool hides the trocar) or a retreat (it does not depend on perception)."""
        if self.stage in (Stage.INSERT, Stage.RETREAT):
            return None
        pc = self.pc
        fresh = self._last_good_t is not None and now - self._last_good_t <= self.cfg.perception.stale_after_s
        if not fresh:
            self._good_streak = 0  # resuming needs resume_frames new good frames
        self._blind = not fresh and self._may_go_blind()
        if self.stage == Stage.ACQUIRE or self._blind:
            return None
        if not self.paused and not fresh:
            self.paused = True
            self.pauses += 1
            self._lost_since = now if self._lost_since is None else self._lost_since
        elif self.paused and fresh and self._good_streak >= pc.resume_frames:
            self.paused = False
            self._lost_since = None
        if not self.paused:
            return None
        lost_from = self._lost_since if self._lost_since is not None else now
        if now - lost_from > pc.abort_lost_s:
            return self._aborted(f"trocar lost for more than {pc.abort_lost_s:.1f} s in {self.stage.value}", tel)
        return self._stopped("trocar lost", tel, paused=True)

    def _lost_retreat_due(self, now: float) -> bool:
        """Lost ``lost_retreat_s`` while aligning the tip onto the ray or approaching (not blind):
        holding still keeps whatever hides the TEP where it is (render trials: the instrument tip,
        short of the ray or with the tool still turning, covered it and the loss lasted to the abort)."""
        s = self.pc.lost_retreat_s
        return (s > 0 and self.paused and self.stage in (Stage.ALIGN_XY, Stage.APPROACH)
                and self._lost_since is not None and now - self._lost_since >= s)

    def _retreat_lost(self, now: float, q: np.ndarray, tel: dict) -> PlanStep:
        """The gate flow's retreat and fresh acquisition (a retry) for a loss: backing off along the
        tool axis moves the TEP's image away from the tip's."""
        stage, lost_s = self.stage.value, now - self._lost_since
        self.paused, self._lost_since = False, None
        return self._fail_gate(self._cycle(now, q, tel),
                               GateFailure(f"trocar lost for {lost_s:.1f} s in {stage} (hidden by the instrument?)"))

    def _timed_out(self, tel: dict) -> PlanStep | None:
        """The abort when the stage has run longer than its ``planner.timeouts`` entry, else None."""
        timeout = getattr(self.pc.timeouts, _TIMEOUTS[self.stage])
        if self._stage_time > timeout:
            return self._aborted(f"{self.stage.value} timed out after {timeout:.1f} s", tel)
        return None

    def _cycle(self, now: float, q: np.ndarray, tel: dict) -> _Cycle:
        """What the stage handlers work on this cycle; the axis error and the TEP estimate into ``tel``."""
        T = self.kin.forward(q)
        p, d = T[:3, 3], T[:3, 2]
        axis = self.axis_base
        tep_est = self.points.estimate
        d_target = -axis if axis is not None else None
        if d_target is not None:
            tel["axis_err_rad"] = float(angle_between_axes(d, d_target))
        if tep_est is not None:
            tel["tep_base"] = [float(x) for x in tep_est.point]
            tel["depth_std_mm"] = float(tep_est.along_std_mm)
        return _Cycle(now, q, p, d, axis, tep_est, d_target, tel)

    def _check_tip(self, tel: dict) -> PlanStep | None:
        """The abort when the instrument tip is seen too far from where the hand-eye puts it (while
        the tip corrects it, ``TIP_STAGES``), else None; the tip corrector's state into ``tel``."""
        if self.tip is None or self.stage not in TIP_STAGES:
            return None
        if self.tip.status.state == "too_far":
            corr = np.hypot(*self.tip.status.correction_px)
            return self._aborted(f"instrument tip seen {corr:.1f} px from where the hand-eye calibration puts it "
                                 f"(limit {self.pc.tip.max_correction_px:.0f} px): check the calibration and the "
                                 f"instrument", tel)
        tel["tip"] = self.tip.status.state
        return None

    def _dispatch(self, cy: _Cycle) -> PlanStep:
        """The stage's handler."""
        match self.stage:
            case Stage.RETREAT:
                return self._step_retreat(cy)
            case Stage.ACQUIRE:
                return self._step_acquire(cy)
            case Stage.ALIGN_AXIS | Stage.ALIGN_XY | Stage.APPROACH:
                return self._step_motion(cy)
            case Stage.INSERT:
                return self._step_insert(cy)
        raise AssertionError(f"unhandled stage {self.stage}")

    # ------------------------------------------------------------------ the stages
    def _step_acquire(self, cy: _Cycle) -> PlanStep:
        """Stopped until ``acquire_frames`` good frames in a row gave the axis and the TEP (and the tip
        was seen, or waited for ``tip.wait_s``); then ``align_axis``, in this cycle already."""
        pc = self.pc
        if self._acquire_t0 is None:
            self._acquire_t0 = cy.now
        tip_wait = self.tip is not None and self.tip.status.state == "waiting"
        if tip_wait and cy.now - self._acquire_t0 > pc.tip.wait_s:
            if pc.tip.required:
                return self._aborted(f"instrument tip not seen in {pc.tip.wait_s:.1f} s "
                                     f"({self.tip.status.sightings} sightings, need {pc.tip.min_frames}): "
                                     f"check the camera's view of the tip or set planner.tip.required false", cy.tel)
            self.tip.give_up()
            tip_wait = False
        if not (self._good_streak >= pc.acquire_frames and cy.axis is not None and cy.tep_est is not None
                and not tip_wait):
            return self._stopped("acquiring", cy.tel)
        self._hold_tip = cy.p.copy()
        self._enter(Stage.ALIGN_AXIS, cy.now)
        return self._step_motion(cy)

    def _step_motion(self, cy: _Cycle) -> PlanStep:
        """The motion stages (``MOTION_STAGES``): the reach check while aligning and the gate's watch
        of the estimate first, then the stage's own handler."""
        if self.stage in (Stage.ALIGN_AXIS, Stage.ALIGN_XY) and self._check_reach(cy.tep_est, cy.axis):
            return self._finished(cy.tel)
        if (failure := self.gate_flow.watch(cy.now, self.stage, cy.q, self.estimates, cy.tel)) is not None:
            return self._fail_gate(cy, failure)
        handler = {Stage.ALIGN_AXIS: self._step_align_axis, Stage.ALIGN_XY: self._step_align_xy,
                   Stage.APPROACH: self._step_approach}[self.stage]
        return handler(cy)

    def _step_align_axis(self, cy: _Cycle) -> PlanStep:
        """Rotate about the tip until the tool axis is anti-parallel to the trocar axis, the tip held
        (or moving with ``overlap_approach`` / ``combine_alignment``); then ``align_xy``, or the
        approach straight away when combined and already on the ray."""
        pc, q, p, tel = self.pc, cy.q, cy.p, cy.tel
        if pc.overlap_approach:
            v = self._overlap_velocity(q, cy.tep_est, tel)
        else:
            hold = self._hold_tip if self._hold_tip is not None else p
            v = (hold - p) * pc.gain_lateral
            if pc.combine_alignment:
                v = v + self._xy_offset(q, cy.tep_est.point) * pc.gain_lateral
        qdot = self._servo(q, self._cap(v, self.v_tip_max), cy.d_target, pc.w_max_rad_s)
        if self._converged(tel["axis_err_rad"] < pc.axis_tol_rad):
            self._enter(Stage.APPROACH if pc.combine_alignment and self._xy_ok(q, cy.tep_est) else Stage.ALIGN_XY,
                        cy.now)
        return self._running(self._velocity(qdot), tel)

    def _step_align_xy(self, cy: _Cycle) -> PlanStep:
        """Translate in the tool's XY plane onto the camera->TEP ray (beside it while a blurred hub is
        waited for), probing sideways for parallax where the depth needs it; then the approach."""
        pc, q, p, d, tep_est, tel = self.pc, cy.q, cy.p, cy.d, cy.tep_est, cy.tel
        on_ray_offset = self._xy_offset(q, tep_est.point)
        lateral_ray = float(np.linalg.norm(on_ray_offset))
        # waiting for a focused hub, or still turning onto the axis: beside the ray, so that the
        # instrument does not hide the hub (the TEP is hidden on the ray; blind only when aligned)
        turning = pc.turn_standoff and tel["axis_err_rad"] >= pc.axis_tol_rad
        offset = on_ray_offset + self.gate_flow.hub_standoff(self.estimates, q, tep_est.point, on_ray_offset, turning)
        lateral = float(np.linalg.norm(offset))
        tel["lateral_mm"] = lateral_ray
        # triangulated depth only (ray mode, or no hub measurements, e.g. learned perception
        # with measure_hub off): wait for enough parallax; not while a hub the depth of field
        # blurred is waited for (closing in, beside the ray, focuses it)
        ray_only = self.estimates.depth_mode == "ray" or (self.hub_depths == 0 and not self.gate_flow.hub_pending)
        need_std = self.cfg.depth.max_along_std_mm if ray_only else self.cfg.depth.max_along_std_fused_mm
        depth_parallax = need_std > 0 and tep_est.along_std_mm > need_std
        need_parallax = depth_parallax or self.gate_flow.needs_parallax(self.estimates)
        if self._probe is not None and self._probe_for_gate and not need_parallax:
            self._probe = None  # the gate's probe ends as soon as the rays can confirm the hub depth
        if need_parallax and pc.probe_mm > 0 and lateral < 3 * pc.xy_tol_mm and self._probe is None:
            # sideways across the camera's view, alternating sides (each probe and its return
            # add baseline; the depth window keeps it)
            side = np.cross(d, self.T_base_cam(q)[:3, 2])
            side = side / (np.linalg.norm(side) + 1e-12)
            self._probe = p + self._probe_sign * side * pc.probe_mm
            self._probe_sign = -self._probe_sign
            self._probe_for_gate = not depth_parallax
        if self._probe is not None:
            e = self._probe - p - d * ((self._probe - p) @ d)
            if np.linalg.norm(e) < 0.1:
                self._probe = None
            v = self._velocity_to(e)
        elif pc.overlap_approach:
            v = self._overlap_velocity(q, tep_est, tel, offset)
            tel["lateral_mm"] = lateral_ray
        else:
            v = self._velocity_to(offset)
        qdot = self._servo(q, self._cap(v, self.v_tip_max), cy.d_target, pc.w_max_rad_s)
        self._remaining_mm = tel.get("remaining_mm", np.inf)
        self._on_ray = lateral_ray < pc.xy_tol_mm and tel["axis_err_rad"] < pc.axis_tol_rad
        # a hub the depth of field blurred: aligned, the overlap approach closes in until it focuses
        ok = self._on_ray and not need_parallax and not self.gate_flow.focus_pending
        if self._converged(ok):
            if self._check_reach(tep_est, cy.axis, force=True):
                return self._finished(tel)
            self._enter(Stage.APPROACH, cy.now)
        return self._moving_step(qdot, tel)

    def _step_approach(self, cy: _Cycle) -> PlanStep:
        """Along the camera->TEP ray with the adaptive gain (slow in the near zone), correcting the
        lateral offset and the axis; the gate before the near zone; then the insertion (crossing the
        TEP while moving with ``pass_through``, else from rest)."""
        pc, q, p, tep_est, tel = self.pc, cy.q, cy.p, cy.tep_est, cy.tel
        tep = tep_est.point
        w = p - self.T_base_cam(q)[:3, 3]
        w_hat = w / np.linalg.norm(w)
        x = float((tep - p) @ w_hat)  # remaining distance along the camera->tip ray
        offset = self._xy_offset(q, tep)
        lateral = float(np.linalg.norm(offset))
        margin = self.estimates.depth_margin(tep_est)
        self._remaining_mm = x
        self._on_ray = lateral < pc.xy_tol_mm and tel["axis_err_rad"] < pc.axis_tol_rad
        tel.update(remaining_mm=x, lateral_mm=lateral)
        v_cap = self.v_tip_max if pc.use_depth_speed else pc.v_blind_mm_s
        near = x - margin < pc.near_mm
        if near:  # near (within the depth uncertainty): slow
            v_cap = min(v_cap, pc.v_near_mm_s)
        aligned = lateral < pc.approach_lateral_tol_mm and tel["axis_err_rad"] < pc.approach_axis_tol_rad
        if aligned and self._aligned == 0:
            self._aligned_since = cy.now
        self._aligned = self._aligned + 1 if aligned else 0
        # the gate: checked once aligned within gate.lead_mm of the near zone; until it passes the
        # tip goes no closer than the near zone's edge
        standoff = margin + pc.near_mm
        pending = self.gate_flow.pending
        gate_now = (not self.gate_flow.depth_ok or self._blind
                    or (self._aligned >= pc.settle_cycles and self._seen_since_aligned()
                        and x - standoff < pc.gate.lead_mm))
        if pending and gate_now:
            if (failure := self.gate_flow.check(cy.now, self.estimates, tel)) is not None:
                return self._fail_gate(cy, failure)
            pending = False
        x_goal = x - standoff if pending else x
        v_along = self._speed(x_goal, v_cap) if x_goal > 0 else -self._speed(-x_goal, pc.v_near_mm_s)
        # along the ray past the estimate by this much before the tool-Z insertion takes over
        # (on the ray the tip meets the true TEP whatever the depth error)
        overshoot = min(pc.pass_through_overshoot_sigma * tep_est.along_std_mm, pc.pass_through_overshoot_max_mm)
        through = (pc.pass_through and near and self._aligned >= pc.settle_cycles
                   and x > -pc.approach_tol_mm - overshoot)
        if through:  # aligned: keep v_near up to the TEP and cross it into the insertion
            v_along = min(v_cap, pc.v_near_mm_s)
            tel["pass_through"] = True
        v = w_hat * v_along + self._cap(offset * pc.gain_lateral, self.v_tip_max)
        qdot = self._servo(q, self._cap(v, self.v_tip_max), cy.d_target, pc.w_max_rad_s)
        if through and x + overshoot <= max(pc.approach_tol_mm, v_along * self.dt):
            # the tip reaches the TEP within this cycle: the insertion takes over while moving
            return self._enter_insertion(cy, tep, x)
        if self._converged(abs(x) < pc.approach_tol_mm and aligned):
            return self._enter_insertion(cy, tep, x)
        return self._moving_step(qdot, tel)

    def _enter_insertion(self, cy: _Cycle, tep: np.ndarray, x: float) -> PlanStep:
        """Into ``insert`` with the tip ``x`` mm before the TEP ``tep`` along the ray: with
        ``pass_through`` its first velocity cycle, else a stop before the tool-Z move."""
        pc = self.pc
        self._enter(Stage.INSERT, cy.now)
        if pc.pass_through:
            self._start_insertion(cy.q, cy.p, cy.d, tep)
            return self._insert_velocity(cy.q, cy.tel)
        # pure tool-Z: only the prismatic joint moves; it reaches x + depth beyond here
        dz = max(0.0, x) + pc.insertion_depth_mm
        self._insert_target = cy.q + np.array([0.0, 0.0, dz, 0.0, 0.0])
        self._insert_sent = False
        self._qdot_prev = np.zeros(5)
        return self._stopped("", cy.tel)

    def _step_insert(self, cy: _Cycle) -> PlanStep:
        """The insertion: by velocity with ``pass_through`` (:meth:`_insert_velocity`), else one
        absolute tool-Z move, held until it arrives; then ``done``."""
        pc, q, tel = self.pc, cy.q, cy.tel
        if pc.pass_through:
            if self._insert_target is None:  # converged at rest (not crossed while moving)
                tep = cy.tep_est.point if cy.tep_est is not None else cy.p
                self._start_insertion(q, cy.p, cy.d, tep)
            return self._insert_velocity(q, tel)
        tgt = self._insert_target
        tel["insert_remaining_mm"] = float(tgt[2] - q[2])
        if not self._insert_sent:
            self._insert_sent = True
            self._stop_sent = False
            T_now = self.kin.forward(q)
            entry = self.tep_base if self.tep_base is not None else T_now[:3, 3]
            move = Command("move", q_target=tgt, v_max=pc.v_insert_mm_s,
                           reference={"entry_point": entry, "direction": T_now[:3, 2]})
            return self._running(move, tel)
        if abs(tgt[2] - q[2]) < max(0.01, 2 * self.kin.resolution[2]):
            self._enter(Stage.DONE, cy.now)
            self.reason = "inserted"
            return self._finished(tel)
        return self._running(Command("hold"), tel)

    # ------------------------------------------------------------------ the retreat
    def _fail_gate(self, cy: _Cycle, failure: GateFailure) -> PlanStep:
        """A failed gate: its reason becomes the planner's, the retreat's target is set
        (:meth:`GateFlow.fail`) and the retreat's first step is this cycle's."""
        self.reason = failure.reason
        self.gate_flow.fail(cy.p, cy.d, failure, self.estimates)
        self._enter(Stage.RETREAT, cy.now)
        return self._step_retreat(cy)

    def _step_retreat(self, cy: _Cycle) -> PlanStep:
        """Back along the tool axis (no rotation) to the gate flow's ``retreat_target``; there, acquire
        the trocar afresh, or, after ``max_retries`` re-acquisitions, abort."""
        q, tel = cy.q, cy.tel
        e = self.gate_flow.retreat_target - self.kin.forward(q)[:3, 3]
        tel["retreat_remaining_mm"] = float(np.linalg.norm(e))
        if not self._converged(float(np.linalg.norm(e)) < 0.05):
            cmd = self._velocity(self._servo(q, self._velocity_to(e), None, 0.0))
            cmd.perception_time = None  # backing off does not depend on perception (like the insertion)
            return self._running(cmd, tel, "retreating: " + self.reason)
        if self.gate_flow.out_of_retries:
            return self._aborted(f"pre-insertion gate failed {self.gate_failures} times, last: {self.reason}", tel)
        self.estimates.forget_trocar()
        self._good_streak = 0
        self.gate_flow.rearm()
        self._aligned = self._unreachable = 0
        self._enter(Stage.ACQUIRE, cy.now)
        return self._stopped("acquiring again", tel)

    # ------------------------------------------------------------------ reachability
    def docked_q(self, tep: np.ndarray, axis: np.ndarray, depth_mm: float = 0.0) -> np.ndarray:
        """Joints with the tip ``depth_mm`` past the TEP along the insertion direction ``-axis``."""
        return docked_q(self.kin, tep, axis, depth_mm)

    def unreachable_reason(self, tep: np.ndarray, axis: np.ndarray) -> str | None:
        """Why the docked or the inserted pose lies outside the joint range (None: both inside)."""
        return unreachable_reason(self.kin, self.limits, tep, axis, self.pc.insertion_depth_mm)

    def _check_reach(self, tep_est, axis: np.ndarray | None, force: bool = False) -> str | None:
        """Reachability while aligning, once the estimate rests on ``REACH_MIN_RAYS`` rays and its
        depth is known to ~1 mm: out of reach for ``REACH_CONFIRM`` cycles in a row aborts (an early
        outlier ray can mislead the first estimates for a few frames). ``force`` (entering the
        approach, the estimate converged): one verdict aborts."""
        if axis is None or tep_est is None:
            return None
        if not force and (tep_est.n < self.REACH_MIN_RAYS or tep_est.along_std_mm > 1.0):
            return None
        why = self.unreachable_reason(tep_est.point, axis)
        self._unreachable = self._unreachable + 1 if why else 0
        if why and (force or self._unreachable >= self.REACH_CONFIRM):
            self.abort(why)
            return why
        return None

    # ------------------------------------------------------------------ insertion
    def _start_insertion(self, q: np.ndarray, p: np.ndarray, d: np.ndarray, tep: np.ndarray) -> None:
        """Insertion by velocity on the prismatic (tool-Z) joint alone: from the tip ``p`` to the
        TEP's depth along the tool axis ``d`` (if still ahead) plus ``insertion_depth_mm``. The safety
        layer's insertion reference is the tool axis line through the tip, entered at the TEP's
        depth along it."""
        along = float((tep - p) @ d)
        self._insert_target = q + np.array([0.0, 0.0, max(0.0, along) + self.pc.insertion_depth_mm, 0.0, 0.0])
        self._insert_reference = {"entry_point": p + d * along, "direction": d.copy()}
        self._insert_sent = False

    def _insert_velocity(self, q: np.ndarray, tel: dict) -> PlanStep:
        """One cycle of the velocity insertion: pure tool-Z at ``v_insert_mm_s``, braking at the
        acceleration cap onto the target depth, then a stop and ``done``. Independent of
        perception (the tool hides the trocar)."""
        pc = self.pc
        remaining = float(self._insert_target[2] - q[2])
        tel["insert_remaining_mm"] = remaining
        if remaining < max(0.01, 2 * self.kin.resolution[2]):
            self._enter(Stage.DONE, self._last_now)
            self.reason = "inserted"
            return self._finished(tel)
        a = float(self.a_limit[2])
        vz = min(pc.v_insert_mm_s, float(self.v_limit[2]), np.sqrt(2.0 * a * remaining), remaining / self.dt)
        qdot = self._accel_limited(np.array([0.0, 0.0, vz, 0.0, 0.0]))
        cmd = self._velocity(qdot)
        cmd.perception_time = None  # does not depend on perception
        if not self._insert_sent:
            self._insert_sent = True
            cmd.reference = self._insert_reference
        return self._running(cmd, tel)

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _cap(v: np.ndarray, v_max: float) -> np.ndarray:
        n = float(np.linalg.norm(v))
        return v if n <= v_max or n == 0 else v * (v_max / n)

    def _velocity_to(self, e: np.ndarray) -> np.ndarray:
        """Tip velocity towards an offset ``e`` with the adaptive gain, capped."""
        n = float(np.linalg.norm(e))
        if n < 1e-9:
            return np.zeros(3)
        return e / n * self._speed(n, self.v_tip_max)

    def _xy_offset(self, q: np.ndarray, tep: np.ndarray) -> np.ndarray:
        """Translation in the tool's XY plane that puts the tip on the camera->TEP line.

        Under a pure translation the camera->tip vector ``w`` is fixed, so the tip ``p'`` is
        on the line iff ``tep - p'`` is parallel to ``w``: ``p' = tep - s w`` with ``s`` chosen
        so that ``p' - p`` is perpendicular to the tool axis."""
        T = self.kin.forward(q)
        p, d = T[:3, 3], T[:3, 2]
        c = self.T_base_cam(q)[:3, 3]
        w = p - c
        s = float((tep - p) @ d) / float(w @ d)
        return tep - s * w - p

    def _xy_ok(self, q: np.ndarray, tep_est) -> bool:
        return float(np.linalg.norm(self._xy_offset(q, tep_est.point))) < self.pc.xy_tol_mm
