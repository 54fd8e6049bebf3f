"""The pre-insertion gate in the planner's cycle: when it decides, what it holds the motion for,
and the retreat after a failure.

:class:`GateFlow` keeps what the gate knows across one docking: every verdict (``events``), the
failures (``failures``), whether it passed in this approach (``passed``), whether the rays confirm
the hub depth (``depth_ok``), whether it waits for what only a focused view gives (a hub size the
depth of field hid, the trocar-model fit's axes: ``focus_pending``), where a retreat goes
(``retreat_target``) and the TEP a target switch left (``first_target``). The checks themselves
are :class:`~colibri_dock.planning.gate.InsertionGate`'s (and the target switch, here); the motion
stays :class:`~colibri_dock.planning.planner.StagedPlanner`'s, whose stage handlers call these
methods: ``watch`` every aligning / approaching cycle, ``check`` once per approach, ``fail`` to
start the retreat, ``out_of_retries`` / ``rearm`` where it ends.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from colibri_core.kinematics import Kinematics
from colibri_dock.config import PlannerConfig
from colibri_dock.planning.fusion import PointEstimate
from colibri_dock.planning.gate import CONFIRMED, CONTRADICTED, WAITING, InsertionGate
from colibri_dock.planning.intake import BaseFrameEstimates
from colibri_dock.planning.limits import PlannerLimits, docked_q
from colibri_dock.planning.types import MOTION_STAGES, Stage

__all__ = ["GateFailure", "GateFlow"]

_RETREAT_MARGIN = np.array([0.05, 0.05, 0.05, 1e-3, 1e-3])   # the retreat's pose this far inside the joint range


class GateFailure(NamedTuple):
    """A failed gate: why (one line), whether the hub size contradicted the rays, and whether the
    retreat ends the docking (no re-acquisition: ``final``)."""

    reason: str
    hub_contradicted: bool = False
    final: bool = False


class GateFlow:
    """The gate's state and decisions for :class:`~colibri_dock.planning.planner.StagedPlanner`.

    ``gate`` None (``planner.gate.enabled`` off): nothing is checked, the depth counts as confirmed.
    ``sharp_far_mm``: how near the camera must come for the lens to image the TEP sharp enough for a
    hub size (None: no optics known, no focus hold).
    """

    MIN_RAYS = 10   # rays under an established TEP estimate (the target switch)

    def __init__(self, config: PlannerConfig, gate: InsertionGate | None, kinematics: Kinematics,
                 limits: PlannerLimits, sharp_far_mm: float | None) -> None:
        self.pc = config
        self.gate = gate
        self.kin = kinematics
        self.limits = limits
        self.sharp_far_mm = sharp_far_mm
        self.events: list[dict] = []   # every gate verdict (t, ok, reason, what it measured)
        self.failures = 0
        self.passed = False            # the gate passed in this approach
        self.depth_ok = gate is None   # the gate's depth cross-check holds (updated every cycle)
        self.hub_pending = False       # ... it waits for a hub size the depth of field hid so far
        self.fit_pending = False       # ... or for the trocar-model fit's axes (planner.fit_focus_s)
        self.fit_focused_since: float | None = None   # when that wait reached the focused distance
        self.retreat_target: np.ndarray | None = None
        self.first_target: np.ndarray | None = None   # the TEP before the first target switch (kept across retreats)
        self._final = False            # a failure that ends the docking after its retreat

    # ------------------------------------------------------------------ the verdicts
    @property
    def pending(self) -> bool:
        """The gate is on and has not passed in this approach."""
        return self.gate is not None and not self.passed

    def check(self, now: float, estimates: BaseFrameEstimates, tel: dict) -> GateFailure | None:
        """The gate, once per approach when the tip is near the TEP and aligned: None when it passes
        (or is off), else the failure (the planner retreats)."""
        if self.gate is None:
            self.passed = True
            return None
        verdict = self.gate.check(estimates)
        self.events.append({"t": float(now), "ok": verdict.ok, "reason": verdict.reason, **verdict.values})
        tel["gate"] = "passed" if verdict.ok else "failed"
        if verdict.ok:
            self.passed = True
            return None
        v = verdict.values
        if (self.pc.gate.target_switch and self.first_target is None and self._known(estimates.points.estimate)
                and v.get("tip_tep_offset_px", 0.0) > v.get("tip_tep_limit_px", np.inf)):
            # the tip is on the ray of an established TEP and the detections are elsewhere: they jumped
            # before the estimate restarted; the re-acquisition is held to the TEP it followed
            self.first_target = estimates.points.estimate.point.copy()
        return GateFailure(verdict.reason, v.get("hub_contradicted", False))

    def watch(self, now: float, stage: Stage, q: np.ndarray, estimates: BaseFrameEstimates,
              tel: dict) -> GateFailure | None:
        """Every cycle while aligning / approaching: the gate's axis and depth checks. Sets
        ``depth_ok`` (the rays confirm the hub depth) and the focus holds; a contradiction fails the
        gate at once."""
        if self.gate is None or stage not in MOTION_STAGES:
            return None
        values: dict = {}
        if (switch := self._target_switch(estimates, values)) is not None:
            self.events.append({"t": float(now), "ok": False, "reason": switch.reason, "stage": stage.value, **values})
            return switch
        state, why = self.gate.watch(estimates, values)
        self.depth_ok = state == CONFIRMED
        self.hub_pending = (state == WAITING and values.get("hub_depths", 0) < self.pc.gate.min_hub
                            and estimates.hub_defocused > 0)
        self.fit_pending = self._wants_fit_axes(now, stage, q, estimates)
        tel["depth_check"] = state
        if state != CONTRADICTED:
            return None
        self.events.append({"t": float(now), "ok": False, "reason": why, "stage": stage.value, **values})
        return GateFailure(why, values.get("hub_contradicted", False))

    def _target_switch(self, estimates: BaseFrameEstimates, values: dict) -> GateFailure | None:
        """``gate.target_switch``: the estimate of an established TEP (:meth:`_known`) restarted while
        aligning / approaching on a detection away from it (``BaseFrameEstimates.switched_from``: the
        perception jumped to another target, e.g. a look-alike found while the tip hid the TEP):
        fail at once, so the planner never steers to the new target near the eye. Re-acquired after
        that retreat, a TEP farther than ``max_target_shift_mm`` across the newest ray from the one
        before the switch was seen in two places: the retreat ends the docking. (A restart of an
        estimate not yet established is the estimator correcting itself: no failure.)"""
        c = self.pc.gate
        before, estimates.switched_from = estimates.switched_from, None   # read once
        if not c.target_switch:
            return None
        if before is not None and self._known(before):
            self.first_target = before.point.copy() if self.first_target is None else self.first_target
            shift = self._shift_mm(estimates, before.point)
            values.update(target_switch=True, target_shift_mm=shift)
            return GateFailure("the TEP estimate restarted while the tool moved: the perception jumped to another "
                               f"target ({shift or 0.0:.1f} mm across the ray from the one it followed)")
        shift = None if self.first_target is None else self._shift_mm(estimates, self.first_target)
        if shift is None or shift <= c.max_target_shift_mm:
            return None
        values.update(target_shift_mm=shift)
        return GateFailure(f"the re-acquired TEP is {shift:.1f} mm from the one before the perception switched "
                           f"targets (limit {c.max_target_shift_mm:g} mm): the trocar was seen in two places",
                           final=True)

    def _known(self, est: PointEstimate | None) -> bool:
        """An established TEP position (one a restart moved away from, the re-acquisition is held to):
        the rays confirmed its depth (``depth_ok`` as of the last cycle), it is known along its ray to
        a third of ``max_target_shift_mm``, and rests on ``MIN_RAYS`` rays."""
        return (est is not None and est.valid and self.depth_ok and est.n >= self.MIN_RAYS
                and est.along_std_mm <= self.pc.gate.max_target_shift_mm / 3.0)

    @staticmethod
    def _shift_mm(estimates: BaseFrameEstimates, point: np.ndarray) -> float | None:
        """How far ``point`` is from the TEP estimate across the newest ray (what one view fixes)."""
        est, u = estimates.points.estimate, estimates.points.newest_ray
        if est is None or not est.valid or u is None:
            return None
        w = np.asarray(point, float) - est.point
        return float(np.linalg.norm(w - float(w @ u) * u))

    def fresh_detections(self, aligned_since: float | None, estimates: BaseFrameEstimates) -> bool:
        """The gate's tip check compares the latest ``gate.tip_frames`` TEP detections with the tip:
        they must have been captured since the tip came onto the ray at ``aligned_since`` (a detection
        from while it moved there, the frame's latency ago, puts the TEP beside the tip)."""
        fresh = sum(1 for t, _, _ in estimates.recent if aligned_since is not None and t >= aligned_since)
        return fresh >= self.pc.gate.tip_frames

    def needs_parallax(self, estimates: BaseFrameEstimates) -> bool:
        """The gate compares the hub depth with the ray depth; with too little parallax the rays
        cannot confirm it, so align_xy probes for more (only when there are hub depths)."""
        if self.gate is None or estimates.hub_distrusted:
            return False
        ray = estimates.points.ray_only()
        return (estimates.points.hub_only() is not None and ray is not None
                and ray.along_std_mm > self.pc.gate.max_ray_std_mm)

    # ------------------------------------------------------------------ the focus holds
    @property
    def focus_pending(self) -> bool:
        """The gate waits for what only a focused view gives: a hub size the depth of field hid
        (``hub_pending``) or the trocar-model fit's axes (``fit_pending``); align-xy holds beside
        the ray, closing in to ``sharp_far_mm``."""
        return self.hub_pending or self.fit_pending

    def _wants_fit_axes(self, now: float, stage: Stage, q: np.ndarray, estimates: BaseFrameEstimates) -> bool:
        """``planner.fit_focus_s``: align-xy's hold while the gate's fit check lacks the fit's axes,
        until ``fit_focus_s`` after the camera came within ``sharp_far_mm`` of the TEP (then the
        gate decides as before)."""
        need = self.pc.gate.min_fit_axes
        tep = estimates.tep_base
        if (self.pc.fit_focus_s <= 0 or self.gate is None or not self.gate.fits_trocar or need <= 0
                or self.sharp_far_mm is None or stage != Stage.ALIGN_XY or tep is None):
            return False
        if estimates.fitted_axes() >= need and estimates.axis_from_fit:
            return False
        if float(np.linalg.norm(tep - estimates.T_base_cam(q)[:3, 3])) > self.sharp_far_mm + 0.1:
            return self.fit_focused_since is None or now - self.fit_focused_since < self.pc.fit_focus_s
        if self.fit_focused_since is None:
            self.fit_focused_since = now
        return now - self.fit_focused_since < self.pc.fit_focus_s

    def unconfirmed_hub_mm(self, estimates: BaseFrameEstimates, q: np.ndarray, tep: np.ndarray,
                           rays_room_mm: float) -> float:
        """The extra stand-off while the rays have not confirmed the hub depth: the hub's worst error
        (``gate.hub_error_rel`` of the camera's distance). While a hub the depth of field blurred is
        waited for (no hub depth to err yet), no more than keeps the camera out beyond
        ``sharp_far_mm``, where the lens images it sharp enough to measure, ``rays_room_mm`` (the
        room the rays' own margin leaves) permitting; else the hold may never see it focus."""
        distance = float(np.linalg.norm(tep - estimates.T_base_cam(q)[:3, 3]))
        worst = self.pc.gate.hub_error_rel * distance
        if not self.focus_pending or self.sharp_far_mm is None:
            return worst
        return min(worst, max(0.0, rays_room_mm - (distance - self.sharp_far_mm)))

    def hub_standoff(self, estimates: BaseFrameEstimates, q: np.ndarray, tep: np.ndarray,
                     on_ray_offset: np.ndarray, turning: bool = False) -> np.ndarray:
        """While the gate waits for a focused view (``focus_pending``), or the tool still turns onto
        the axis (``turning``, the planner's ``turn_standoff``): ``hub_standoff_mm`` beside the
        camera->TEP ray, across the plane of the tool axis and that ray (the shaft's image runs in
        it, so it stays off the hub), on the side the tip is already on; else zero."""
        if not (self.focus_pending or turning) or self.pc.hub_standoff_mm <= 0:
            return np.zeros(3)
        d, c = self.kin.forward(q)[:3, 2], estimates.T_base_cam(q)[:3, 3]
        side = np.cross(d, tep - c)
        side /= np.linalg.norm(side) + 1e-12
        sign = -1.0 if float(on_ray_offset @ side) > 0 else 1.0   # the ray on the +side: the tip stays on the -side
        return sign * self.pc.hub_standoff_mm * side

    # ------------------------------------------------------------------ the retreat
    def fail(self, p: np.ndarray, d: np.ndarray, failure: GateFailure, estimates: BaseFrameEstimates) -> None:
        """Count the failure and set the retreat's target: ``gate.retreat_mm`` back from the tip ``p``
        along the tool axis ``d``, shortened where that would leave the joint range (by halves, down to
        none). Where the hub size contradicted the rays, the retries use the rays' depth alone
        (``gate.rays_after_hub_contradiction``)."""
        self.failures += 1
        self._final = self._final or failure.final
        if failure.hub_contradicted and self.pc.gate.rays_after_hub_contradiction:
            estimates.distrust_hub()
        lo, hi = self.limits.q_lo + _RETREAT_MARGIN, self.limits.q_hi - _RETREAT_MARGIN
        back = self.pc.gate.retreat_mm
        while back > 0.1:
            q_back = docked_q(self.kin, p - d * back, -d)
            if np.all((q_back >= lo) & (q_back <= hi)):
                break
            back *= 0.5
        self.retreat_target = p - d * (back if back > 0.1 else 0.0)

    @property
    def out_of_retries(self) -> bool:
        """More failures than ``gate.max_retries`` re-acquisitions allow, or a final one (the trocar
        seen in two places): the retreat ends in an abort."""
        return self._final or self.failures > self.pc.gate.max_retries

    def rearm(self) -> None:
        """After a retreat, for the next acquisition: the gate pending again, the depth unconfirmed."""
        self.fit_focused_since = None
        self.passed = False
        self.depth_ok = self.gate is None
