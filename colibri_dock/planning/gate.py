"""The pre-insertion gate: is the TEP estimate consistent across the views the planner has?

A perception can be wrong and confident (locked on a vessel beside the trocar, a flipped axis, a
biased hub size). Before the tip goes the last stretch to the TEP and into the insertion, the
estimate must pass five checks, each its own function:

* **rays**: the TEP rays kept from all views (``TepPointEstimator.ray_spread_mm``) pass close to
  one point;
* **axis**: the trocar axes of the window agree (a flipped or wandering axis changes between views);
* **fit**: where the perception fits the trocar model, the axis in use is the fit's
  (``min_fit_axes`` of its axes in the window), not the axis network's alone, whose error per view
  is consistent across views (the axis check cannot see it) and reached 8-10 deg on the
  generator's randomized looks, where the fit read none of the frames; while the fitted axes are
  fewer than the axis check needs, each agrees with their mean (``max_few_fit_dev_rad``);
* **depth**: the monocular hub-size depth agrees with the triangulated ray depth within their
  joint uncertainty, and a hub was measured at all (a detection off the trocar shows no hub); once
  the hub size contradicted the rays, the retries take the rays' depth alone
  (``rays_after_hub_contradiction``: a hub model wrong for this trocar or look stays wrong) and the
  hub sizes count only as the trocar's presence;
* **tip**: the instrument tip is seen where the TEP is detected (the latest TEP pixels vs the
  seen tip pixel: with the tip on the camera->TEP ray they coincide in the image).

A failed gate makes the planner retreat along the tool axis and acquire the trocar afresh
(``planner.gate``; bounded retries, then a clean abort). The axis and depth checks also run every
cycle while aligning and approaching (:meth:`InsertionGate.watch`): the planner retreats as soon
as they fail (a confident depth error would otherwise take the tip into the trocar, and a flipped
axis the joints into their limits, before the gate), and until the rays confirm the hub depth the
tip keeps ``hub_error_rel`` of the distance more from the TEP.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from colibri_core.transforms import invert_T
from colibri_dock.config import GateConfig
from colibri_dock.planning.intake import BaseFrameEstimates

CONFIRMED, WAITING, CONTRADICTED = "confirmed", "waiting", "contradicted"   # the depth cross-check's states


@dataclass
class GateVerdict:
    ok: bool
    reason: str = ""                      # why it failed (one line)
    values: dict = field(default_factory=dict)   # what each check measured (logged, tested)


class InsertionGate:
    """``check(estimates) -> GateVerdict``; the checks run in order, the first failure decides."""

    MIN_AXES = 10   # axes seen before the axis checks count

    def __init__(self, config: GateConfig, fits_trocar: bool = False) -> None:
        self.cfg = config
        self.fits_trocar = fits_trocar   # the perception labels the trocar-model fit's axes (the fit check)

    def check(self, est: BaseFrameEstimates) -> GateVerdict:
        values: dict = {}
        for check in (self.rays, self.axis, self.fit, self.depth, self.tip):
            why = check(est, values)
            if why:
                return GateVerdict(False, why, values)
        return GateVerdict(True, "", values)

    def rays(self, est: BaseFrameEstimates, values: dict) -> str | None:
        spread, n = est.points.ray_spread_mm()
        values.update(ray_spread_mm=spread, rays=n)
        if spread > self.cfg.max_ray_spread_mm:
            return (f"the views disagree on the TEP: its {n} rays pass {spread:.2f} mm (RMS) from the estimate "
                    f"(limit {self.cfg.max_ray_spread_mm:.2f} mm)")
        return None

    def axis(self, est: BaseFrameEstimates, values: dict) -> str | None:
        """The latest axes (the outliers the window refused included; the fitted ones alone while
        the window's mean is theirs, ``planner.axis_fit_min``) agree with the axis in use,
        and the axes (of that kind) seen from the views farthest apart agree with each other: a flipped axis
        (mirrored about the viewing ray) turns with the view, and aligning the tool with it turns
        the view by more than the camera's angle to the tool (~23 deg here)."""
        seen, mean = est.checked_axes(), est.axis_base
        if mean is None or len(seen) < self.MIN_AXES:
            return None
        limit = self._axis_limit(est)
        spread = float(np.median(np.arccos(np.clip(seen @ mean, -1.0, 1.0))))
        view_change, axis_change = est.checked_views().spread()
        values.update(axis_spread_rad=spread, view_change_rad=view_change, axis_change_rad=axis_change)
        if spread > limit:
            return (f"the trocar axis differs between views by {np.degrees(spread):.1f} deg (median, limit "
                    f"{np.degrees(limit):.1f} deg)")
        if axis_change > limit:
            return (f"the trocar axis turns with the view: {np.degrees(axis_change):.1f} deg between views "
                    f"{np.degrees(view_change):.1f} deg apart (limit {np.degrees(limit):.1f} deg; a flipped axis?)")
        return None

    def _axis_limit(self, est: BaseFrameEstimates) -> float:
        """``max_axis_spread_rad``; for the network's axes where the fit check requires the fit's
        (they never go into the insertion), ``max_net_axis_spread_rad`` when larger: their error per
        view moved their means 6.0-6.9 deg apart in 13 of 40 render trials and retreated them before the
        fit read a frame, while a flipped axis turns by twice the view change (off by default: at 10 deg
        no render trial gained and one approached on a network axis 14 deg off, docs/docking.md)."""
        c = self.cfg
        if est.axis_from_fit or not (self.fits_trocar and c.min_fit_axes > 0):
            return c.max_axis_spread_rad
        return max(c.max_axis_spread_rad, c.max_net_axis_spread_rad)

    def fit(self, est: BaseFrameEstimates, values: dict) -> str | None:
        """The axis in use rests on ``min_fit_axes`` of the trocar-model fit's axes (checked only
        where the perception fits the model and the planner averages the fit's axes apart)."""
        need = self.cfg.min_fit_axes
        if need <= 0 or not self.fits_trocar:
            return None
        n = est.fitted_axes()
        values["fit_axes"] = n
        if n < need or not est.axis_from_fit:
            return (f"the trocar axis rests on the axis network alone ({n} of the {need} axes of the trocar-model "
                    "fit needed): not confirmed by the trocar's outline")
        return self._few_fits_agree(est, values)

    def _few_fits_agree(self, est: BaseFrameEstimates, values: dict) -> str | None:
        """Fewer fitted axes in use than the axis check's median needs (``MIN_AXES``): each within
        ``max_few_fit_dev_rad`` of their mean. A fit wrong the same way from a few neighbouring views
        outvotes a right one in the robust mean and would pass a median (render 2031/10: 4 fits 13-15
        deg off from ~21 deg views, 1 right; inserted 14 deg off)."""
        limit, seen = self.cfg.max_few_fit_dev_rad, est.checked_axes()
        if limit <= 0 or not len(seen) or len(seen) >= self.MIN_AXES:
            return None
        worst = float(np.max(np.arccos(np.clip(seen @ est.axis_base, -1.0, 1.0))))
        values["few_fit_dev_rad"] = worst
        if worst > limit:
            return (f"the trocar-model fit's {len(seen)} axes disagree: one is {np.degrees(worst):.1f} deg from their "
                    f"mean (limit {np.degrees(limit):.1f} deg with fewer than {self.MIN_AXES})")
        return None

    def watch(self, est: BaseFrameEstimates, values: dict) -> tuple[str, str]:
        """The checks that run every cycle: the axis, then the depth cross-check; ``(state, why)``
        with the depth state, or ``CONTRADICTED`` when either fails."""
        why = self.axis(est, values)
        if why:
            return CONTRADICTED, why
        return self.depth_state(est, values)

    def depth(self, est: BaseFrameEstimates, values: dict) -> str | None:
        state, why = self.depth_state(est, values)
        return None if state == CONFIRMED else why

    def depth_state(self, est: BaseFrameEstimates, values: dict | None = None) -> tuple[str, str]:
        """``(CONFIRMED | WAITING | CONTRADICTED, why)``: the hub-size depth and the ray depth agree
        (or no hub is required and none was measured); too few hub sizes or too little parallax to
        tell yet; or they disagree beyond their joint uncertainty (the planner retreats at once)."""
        c, values = self.cfg, {} if values is None else values
        hub, ray = est.points.hub_only(), est.points.ray_only()
        n_hub = 0 if hub is None else hub[2]
        values["hub_depths"] = n_hub
        if n_hub < c.min_hub:
            if not c.require_hub and n_hub == 0:
                return CONFIRMED, ""
            frames = len(est.views.rays)
            # frames whose hub fit saw a defocused hub are no evidence against it: closer, it focuses
            focused = frames - est.hub_defocused * est.cfg.perception.learned.hub_every
            state = CONTRADICTED if focused >= c.hub_within_frames else WAITING
            defocus = f", {est.hub_defocused} defocused" if est.hub_defocused else ""
            return state, (f"no hub measured around the detected TEP ({n_hub} hub sizes in {frames} frames"
                           f"{defocus}, need {c.min_hub}): the detection is not confirmed by the trocar's shape")
        if est.hub_distrusted:   # it contradicted the rays before: its presence counts, not its size
            values["hub_distrusted"] = True
            return CONFIRMED, ""
        std = np.inf if ray is None else ray.along_std_mm
        values["ray_depth_std_mm"] = std
        if std > c.max_ray_std_mm:
            return WAITING, (f"the rays cannot confirm the hub depth yet (ray depth std {std:.2f} mm > "
                             f"{c.max_ray_std_mm:g} mm: too little parallax)")
        diff = float((hub[0] - ray.point) @ est.points.newest_ray)
        joint = float(np.hypot(hub[1], std))
        values.update(hub_minus_ray_mm=diff, hub_depth_std_mm=hub[1])
        if abs(diff) > c.depth_sigma * joint + c.depth_tol_mm:
            values["hub_contradicted"] = True
            return CONTRADICTED, (f"the hub size puts the TEP {diff:+.2f} mm along the ray from where the rays "
                                  f"do (joint std {joint:.2f} mm, limit {c.depth_sigma:g} stds + "
                                  f"{c.depth_tol_mm:g} mm)")
        return CONFIRMED, ""

    def tip(self, est: BaseFrameEstimates, values: dict) -> str | None:
        """The seen tip against the latest TEP detections; while the TEP is hidden (the tip covers
        it), against the TEP estimate projected into the current view (the tip is fixed in the
        image, so its sightings from before still hold)."""
        seen = seen_tip_px(est)
        recent = list(est.recent)[-self.cfg.tip_frames:]
        if seen is None or not recent:
            return None
        hidden = est.tep_hidden()
        tep_px = est.tep_px_now() if hidden else np.median(np.stack([p for _, p, _ in recent]), axis=0)
        if tep_px is None:
            return None
        values["tep_hidden"] = hidden
        offset_px = float(np.linalg.norm(tep_px - seen))
        tip_depth = float(invert_T(est.T_tool_cam)[2, 3])
        limit_px = self.cfg.max_tip_offset_mm * est.camera.fx / tip_depth
        values.update(tip_tep_offset_px=offset_px, tip_tep_limit_px=limit_px)
        if offset_px > limit_px:
            return (f"the instrument tip is seen {offset_px:.1f} px from the detected TEP just before the insertion "
                    f"(limit {limit_px:.1f} px = {self.cfg.max_tip_offset_mm:g} mm at the tip)")
        return None


def seen_tip_px(est: BaseFrameEstimates) -> np.ndarray | None:
    """Where the image shows the instrument tip: the median of the latest sightings, else the tip
    correction's estimate (the median it applied); None when the tip was never seen."""
    fresh = [tip for _, _, tip in est.recent if tip is not None]
    if len(fresh) >= 3:
        return np.median(np.stack(fresh), axis=0)
    tip = est.tip
    if tip is None or tip.status.state != "corrected":
        return None
    return tip.predicted_px + np.asarray(tip.status.correction_px, float)
