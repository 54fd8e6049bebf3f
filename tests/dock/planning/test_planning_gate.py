"""Closed loop with wrong-but-confident perception injected (``--faults``): the pre-insertion gate
(or the planner's reach check, or the safety layer) stops every one of them before the instrument
touches the eye or the trocar outside the lumen; without the gate the same perception inserts into
the sclera. Few trials each: the 200-trial figures are benchmarks/dock_sim.py's."""

import pytest

from colibri_dock.config import DockConfig
from colibri_dock.sim.faults import DockFaults, FaultSpecError
from colibri_dock.sim.metrics import summarize
from colibri_dock.sim.trial import run_simulation

LUMEN_R = 0.325


def _config(retries: int = 0) -> DockConfig:
    cfg = DockConfig()
    cfg.planner.gate.max_retries = retries
    return cfg


@pytest.mark.parametrize("fault", ["tep_bias:1", "tep_bias:3", "tep_bias:10", "axis_flip", "hub_scale:1.3",
                                   "hub_scale:0.8"])
def test_wrong_confident_perception_never_inserts_outside_the_lumen(fault):
    res = run_simulation(_config(), trials=2, seed=2024, perception="noisy", faults=fault)
    for r in res:
        assert not r.contact["checks"], (fault, r.index, r.contact)           # no eye / trocar contact
        assert r.lateral_mm is None or r.lateral_mm < LUMEN_R                  # nothing crossed beside the lumen
        assert not r.success and r.stage == "aborted" and r.stopped, (r.outcome, r.reason)
        caught = ("pre-insertion gate failed" in r.reason or "out of reach" in r.reason
                  or "timed out" in r.reason or "trocar lost" in r.reason or r.violations)
        assert caught, r.reason


def test_the_gate_is_what_stops_them():
    """The same TEP lock 3 mm beside the trocar, gate off: the tip goes into the sclera."""
    cfg = _config()
    cfg.planner.gate.enabled = False
    res = run_simulation(cfg, trials=2, seed=2024, perception="noisy", faults="tep_bias:3")
    s = summarize(res)
    assert s["contact"]["trials_with_contact"] >= 1 and s["violations_by_check"].get("eye_contact", 0) >= 1
    assert s["contact"]["penetration_mm"]["max"] > 0.1
    gated = summarize(run_simulation(_config(), trials=2, seed=2024, perception="noisy", faults="tep_bias:3"))
    assert gated["contact"]["trials_with_contact"] == 0 and gated["gate"]["trials_aborted"] == 2


def test_wrong_perception_faults_parse_and_need_a_simulated_truth():
    f = DockFaults.parse("tep_bias:3,axis_flip,hub_scale:1.2@0.5")
    w = f.wrong_perception(seed=1, index=2)
    assert (w.tep_bias_mm, w.axis_flip, w.hub_scale, w.start_s) == (3.0, True, 1.2, 0.0)
    assert w.direction_rad == f.wrong_perception(seed=1, index=2).direction_rad   # drawn from (seed, index)
    assert DockFaults.parse("overspeed").wrong_perception(1, 2) is None
    with pytest.raises(FaultSpecError, match="needs a number"):
        DockFaults.parse("tep_bias")
    with pytest.raises(ValueError, match="oracle or noisy"):
        run_simulation(DockConfig(), trials=1, seed=0, perception="render", faults="axis_flip")
