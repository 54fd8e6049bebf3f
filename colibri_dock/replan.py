"""``colibri-dock replay LOG --replan``: a run log's cycles through :class:`~colibri_dock.loop.DockingLoop`
again, with a fresh planner built from the log's header (or another config).

Open loop: each cycle gets the logged robot state, the logged estimate and the logged ``now``, and
the safety violations and robot errors the log records happen again at their cycles. With the
log's own config every re-planned command must equal the logged one (the planner, the loop and the
log are complete and deterministic: a rig log shows what the planner decided from what it saw);
with another config it shows what that planner would have commanded on the same inputs until the
first difference (after it the logged robot no longer follows the re-planned commands). A learned
perception's log re-planned with another ``perception.learned.hub_scale`` gets its hub sizes
rescaled to it (:func:`hub_rescale`).
"""

from __future__ import annotations

import types
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from colibri_dock.config import DockConfig
from colibri_dock.logging_jsonl import LogFormatError
from colibri_dock.perception.base import Estimate
from colibri_dock.planning import Command
from colibri_dock.robot.base import RobotState


@dataclass
class ReplanResult:
    """Per cycle whether the re-planned command equals the logged one; the stage changes of both."""

    cycles: int
    identical: int
    first_difference: dict | None
    stages_logged: list[tuple[float, str]] = field(default_factory=list)
    stages_replanned: list[tuple[float, str]] = field(default_factory=list)

    def text(self) -> str:
        lines = [f"re-planned {self.cycles} cycles: {self.identical} commands identical to the log's"]
        d = self.first_difference
        if d is not None:
            lines.append(f"first difference at cycle {d['cycle']} (t {d['t']:.3f} s, stage {d['stage']}): "
                         f"logged {d['logged']}, re-planned {d['replanned']}")
        fmt = lambda st: ", ".join(f"{s} {t:.2f} s" for t, s in st)  # noqa: E731
        lines.append(f"stages logged:     {fmt(self.stages_logged)}")
        lines.append(f"stages re-planned: {fmt(self.stages_replanned)}")
        return "\n".join(lines)


def estimate_from_json(d: dict | None) -> Estimate | None:
    """The inverse of :meth:`Estimate.to_json` (``hub_refused``, ``axis_source`` back into ``extra``)."""
    if d is None:
        return None
    vec = lambda k: None if d.get(k) is None else np.asarray(d[k], float)  # noqa: E731
    extra = {k: d[k] for k in ("hub_refused", "axis_source") if d.get(k) is not None}
    return Estimate(found=bool(d["found"]), timestamp=float(d["t"]), tep_px=vec("tep_px"), axis_cam=vec("axis_cam"),
                    confidence=float(d.get("confidence", 0.0)), hub_major_px=d.get("hub_major_px"),
                    frame_index=int(d.get("frame", -1)), tip_px=vec("tip_px"), extra=extra)


def _robot_state(rec: dict) -> RobotState:
    r = rec.get("robot") or {}
    return RobotState(q=np.asarray(rec["q"], float), enabled=bool(r.get("enabled", True)),
                      homed=bool(r.get("homed", True)), moving=bool(r.get("moving", False)),
                      fault=bool(r.get("fault", False)), estop=bool(r.get("estop", False)),
                      watchdog=bool(r.get("watchdog", False)), fault_reason=str(r.get("fault_reason") or ""))


class _ReplayExecutor:
    """Sends nothing: the log's violation / robot error is raised again at the cycle it happened."""

    def __init__(self, safety, events: list[dict]) -> None:
        self.safety = safety
        self.t = 0.0
        self._due = [e for e in events if e.get("kind") in ("violation", "robot_error")]

    def execute(self, cmd: Command) -> None:
        while self._due and self._due[0]["t"] < self.t:   # an earlier cycle's (the loop raised it itself)
            self._due.pop(0)
        if cmd.kind == "hold" or not self._due or self._due[0]["t"] > self.t:
            return
        e = self._due.pop(0)
        if e["kind"] == "violation":
            from colibri_dock.safety import SafetyViolation

            raise SafetyViolation(str(e.get("check") or "safety"), str(e.get("detail", "")))
        from colibri_dock.robot.base import RobotError

        raise RobotError(str(e.get("code") or "LOGGED"), str(e.get("detail", "")))


def _cycle_inputs(run: dict, i: int, rec: dict, hub_rescale: float = 1.0) -> tuple[Estimate | None, RobotState]:
    """A cycle record's estimate (its hub size x ``hub_rescale``) and robot state; a record that does
    not hold them is a LogFormatError."""
    try:
        state = _robot_state(rec)
        if state.q.shape != (5,):
            raise ValueError(f"'q' has shape {state.q.shape}")
        est = estimate_from_json(rec.get("estimate"))
        if est is not None and est.hub_major_px is not None and hub_rescale != 1.0:
            est.hub_major_px = float(est.hub_major_px) * hub_rescale
        return est, state
    except (KeyError, TypeError, ValueError) as exc:
        raise LogFormatError(f"{run['path']}: cycle record {i} (t {rec.get('t')}) cannot be re-planned: "
                             f"{type(exc).__name__}: {exc}") from None


def _planner_for(run: dict, config: DockConfig):
    """The planner as the log's run built it (camera, calibrated hand-eye, trocar, safety limits)."""
    from colibri_core.schemas import load_trocar_config
    from colibri_dock.clock import SimClock
    from colibri_dock.safety import SafetyLayer
    from colibri_dock.sim.trial import render_optics
    from colibri_dock.stack import make_planner
    from colibri_dock.view.video import replay_setup

    setup = replay_setup(run)
    safety = SafetyLayer(types.SimpleNamespace(kinematics=setup.kinematics, clock=SimClock()), config.safety)
    planner = make_planner(config, setup.kinematics, setup.camera, setup.T_tool_cam,
                           load_trocar_config(config.files.trocar).trocar, safety,
                           optics=render_optics(config, str((run["header"] or {}).get("perception", ""))),
                           perception=logged_perception(run))
    depth = (run["header"] or {}).get("insertion_depth_mm")
    if depth is not None:   # the simulation's deep-insertion fault
        planner.pc.insertion_depth_mm = float(depth)
    return planner, safety


def logged_perception(run: dict) -> str:
    """The perception kind the log's run planned from (the header's, else its config's)."""
    header = run["header"] or {}
    return str(header.get("perception") or ((header.get("config") or {}).get("perception") or {}).get("kind", ""))


def hub_rescale(run: dict, config: DockConfig) -> float:
    """What re-planning with ``config`` multiplies the logged hub sizes by: the learned perception
    logs its hub sizes times ``perception.learned.hub_scale``, so another scale (a recalibration
    screened on old logs) is ``new / logged``; 1 for the noisy / oracle perceptions' logs."""
    if logged_perception(run) not in ("render", "learned"):
        return 1.0
    # the header's own value (not its whole config: a log of an older schema re-planned with --config)
    learned = (((run["header"] or {}).get("config") or {}).get("perception") or {}).get("learned") or {}
    logged = learned.get("hub_scale", DockConfig().perception.learned.hub_scale)
    try:
        return float(config.perception.learned.hub_scale) / float(logged)
    except (TypeError, ValueError, ZeroDivisionError):
        raise LogFormatError(f"{run['path']}: the header's perception.learned.hub_scale {logged!r} is not a "
                             "positive number") from None


def header_config(run: dict) -> DockConfig:
    from colibri_core.config import ConfigError, config_from_dict

    try:
        return config_from_dict((run["header"] or {}).get("config") or {}, DockConfig,
                                source=f"{run['path']} header config")
    except ConfigError as exc:
        raise LogFormatError(f"{run['path']}: the header's config is not today's ({exc}); pass --config") from None


def replan(run: dict, config: DockConfig | None = None,
           on_cycle: Callable[[dict, Any], None] | None = None) -> ReplanResult:
    """Re-plan a log read by :func:`colibri_dock.replay.load_run` (``config``: None, the log's);
    ``on_cycle(record, planner)`` after each re-planned cycle (what the planner estimates from the
    log's inputs; ``benchmarks/dock_depth_replay.py``)."""
    from colibri_dock.loop import DockingLoop

    cycles = run["cycles"]
    if any(not isinstance(c.get("now"), int | float) for c in cycles):
        raise LogFormatError(f"{run['path']}: a cycle record has no 'now' (logs written before 2026-12-17): "
                             "it cannot be re-planned")
    config = config or header_config(run)
    planner, safety = _planner_for(run, config)
    rescale = hub_rescale(run, config)
    executor = _ReplayExecutor(safety, sorted(run["events"], key=lambda e: e["t"]))
    loop = DockingLoop(planner, executor, types.SimpleNamespace(want_tip=lambda wanted: None))
    identical, first = 0, None
    stages_logged, stages_new = [], []
    rig = (run["header"] or {}).get("source") == "run"   # the rig logs the step's stage, the sim the planner's after it
    for i, rec in enumerate(cycles):
        executor.t = float(rec["t"])
        est, state = _cycle_inputs(run, i, rec, rescale)
        cy = loop.cycle(rec["t"], float(rec["now"]), state, lambda now, q, e=est: (None, e),
                        hold=not rec.get("enabled", True))
        logged = rec.get("planned") or rec.get("command")
        got = cy.step.command.to_json()
        if got == logged:
            identical += 1
        elif first is None:
            first = {"cycle": i, "t": float(rec["t"]), "stage": rec.get("stage"), "logged": logged, "replanned": got}
        if on_cycle is not None:
            on_cycle(rec, planner)
        stage_now = cy.step.stage.value if rig else planner.stage.value
        for st, stage in ((stages_logged, rec.get("stage")), (stages_new, stage_now)):
            if not st or st[-1][1] != stage:
                st.append((float(rec["t"]), stage))
    return ReplanResult(len(cycles), identical, first, stages_logged, stages_new)


def replan_log(path: str | Path, config: DockConfig | None = None) -> ReplanResult:
    from colibri_dock.replay import load_run

    return replan(load_run(path), config)
