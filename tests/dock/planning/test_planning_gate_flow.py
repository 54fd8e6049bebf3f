"""``GateFlow`` on its own (a stub gate, no planner): the verdicts it records, the retries it counts,
the retreat's target inside the joint range, and a gate switched off."""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from colibri_core.kinematics import Kinematics
from colibri_dock.config import DockConfig
from colibri_dock.planning.gate import CONFIRMED, CONTRADICTED, GateVerdict
from colibri_dock.planning.gate_flow import GateFailure, GateFlow
from colibri_dock.planning.limits import PlannerLimits, docked_q
from colibri_dock.planning.types import Stage

KIN = Kinematics()


class StubGate:
    """Answers ``check`` and ``watch`` with what the test set."""

    fits_trocar = False

    def __init__(self, verdict=GateVerdict(True), watch=(CONFIRMED, "")):
        self.verdict, self.watch_state = verdict, watch

    def check(self, estimates):
        return self.verdict

    def watch(self, estimates, values):
        values["hub_contradicted"] = self.watch_state[0] == CONTRADICTED
        return self.watch_state


def _estimates():
    est = SimpleNamespace(hub_defocused=0, tep_base=None, distrusted=False, switched_from=None,
                          points=SimpleNamespace(estimate=None, newest_ray=None))
    est.distrust_hub = lambda: setattr(est, "distrusted", True)
    return est


def _flow(gate, cfg=None, limits=None):
    cfg = cfg or DockConfig()
    return GateFlow(cfg.planner, gate, KIN, limits or PlannerLimits.from_kinematics(KIN), None)


def _pose():
    q = np.array([0.0, 0.0, 5.0, 0.1, -0.05])
    T = KIN.forward(q)
    return q, T[:3, 3], T[:3, 2]


def test_verdicts_are_recorded_and_a_pass_holds_until_rearmed():
    flow, tel = _flow(StubGate(GateVerdict(True, "", {"rays": 9}))), {}
    assert flow.pending and not flow.depth_ok
    assert flow.check(1.5, _estimates(), tel) is None
    assert not flow.pending and tel["gate"] == "passed" and flow.events == [{"t": 1.5, "ok": True, "reason": "",
                                                                            "rays": 9}]
    flow.rearm()
    assert flow.pending and not flow.depth_ok


def test_a_failure_counts_sets_the_retreat_and_the_retries_run_out():
    cfg = DockConfig()
    flow, est = _flow(StubGate(GateVerdict(False, "no hub", {"hub_contradicted": True})), cfg), _estimates()
    q, p, d = _pose()
    for _ in range(cfg.planner.gate.max_retries + 1):
        assert not flow.out_of_retries
        failure = flow.check(2.0, est, {})
        assert failure == GateFailure("no hub", True)
        flow.fail(p, d, failure, est)
    assert flow.out_of_retries and flow.failures == cfg.planner.gate.max_retries + 1
    assert est.distrusted   # rays_after_hub_contradiction (on by default)
    assert flow.retreat_target == pytest.approx(p - d * cfg.planner.gate.retreat_mm)


def test_a_contradiction_while_watching_fails_at_once_with_its_stage():
    flow, tel = _flow(StubGate(watch=(CONTRADICTED, "hub vs rays"))), {}
    q, _, _ = _pose()
    failure = flow.watch(3.0, Stage.APPROACH, q, _estimates(), tel)
    assert failure == GateFailure("hub vs rays", True) and tel["depth_check"] == CONTRADICTED
    assert flow.events[-1]["stage"] == "approach" and not flow.depth_ok
    assert flow.watch(3.1, Stage.ACQUIRE, q, _estimates(), {}) is None   # only in the motion stages


def test_the_retreat_is_shortened_by_halves_to_stay_inside_the_joint_range():
    cfg = DockConfig()
    q, p, d = _pose()
    full = cfg.planner.gate.retreat_mm
    q_half = docked_q(KIN, p - d * full / 2, -d)
    margin = np.array([0.05, 0.05, 0.05, 1e-3, 1e-3]) + 1e-6
    base = PlannerLimits.from_kinematics(KIN)
    tight = replace(base, q_lo=np.minimum(q, q_half) - margin, q_hi=np.maximum(q, q_half) + margin)
    assert not np.all((docked_q(KIN, p - d * full, -d) >= tight.q_lo) & (docked_q(KIN, p - d * full, -d) <= tight.q_hi))
    flow = _flow(StubGate(), cfg, tight)
    flow.fail(p, d, GateFailure("x"), _estimates())
    assert flow.retreat_target == pytest.approx(p - d * full / 2)
    none = replace(base, q_lo=q - 1e-9, q_hi=q + 1e-9)   # no room at all: the retreat stays put
    flow = _flow(StubGate(), cfg, none)
    flow.fail(p, d, GateFailure("x"), _estimates())
    assert flow.retreat_target == pytest.approx(p)


def test_a_gate_switched_off_passes_and_holds_nothing():
    flow, q = _flow(None), _pose()[0]
    assert flow.depth_ok and not flow.pending
    assert flow.watch(0.0, Stage.ALIGN_XY, q, _estimates(), {}) is None
    assert flow.check(0.0, _estimates(), {}) is None and flow.passed and flow.events == []
    assert not flow.needs_parallax(_estimates()) and not flow.focus_pending
