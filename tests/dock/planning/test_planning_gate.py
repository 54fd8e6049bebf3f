"""Closed loop with wrong-but-confident perception injected (``--faults``): the pre-insertion gate
(or the planner's reach check, or the safety layer) stops every one of them before the instrument
touches the eye or the trocar outside the lumen; without the gate the same perception inserts into
the sclera. Few trials each: the 200-trial figures are benchmarks/dock_sim.py's."""

import numpy as np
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
    assert DockFaults.parse("fit_tilt:15").wrong_perception(1, 2).fit_tilt_deg == 15.0
    with pytest.raises(FaultSpecError, match="fit_tilt:15"):
        DockFaults.parse("fit_tilt")
    with pytest.raises(FaultSpecError, match="needs a number"):
        DockFaults.parse("tep_bias")
    with pytest.raises(ValueError, match="oracle or noisy"):
        run_simulation(DockConfig(), trials=1, seed=0, perception="render", faults="axis_flip")


def _axis_bias_config(fit_axis_prob: float, min_fit_axes: int) -> DockConfig:
    """The axis network wrong by a per-trial ~9 deg that every view shares (what the randomized
    looks showed: the axis check cannot see it), the trocar-model fit exact where it is accepted."""
    cfg = _config()
    n = cfg.perception.noisy
    n.axis_bias_sigma_rad, n.axis_sigma_rad, n.axis_outlier_prob = 0.11, 0.01, 0.0
    n.fit_axis_prob, n.fit_axis_sigma_rad, n.fit_axis_bias_sigma_rad = fit_axis_prob, 0.005, 0.0
    cfg.planner.axis_fit_min = 2
    cfg.planner.gate.min_fit_axes = min_fit_axes
    return cfg


def test_no_insertion_on_the_axis_networks_word_alone():
    """gate.min_fit_axes: where the perception fits the trocar model but the fit read no frame, the
    gate refuses the network's axis (a clean abort, nothing touched); with the fit's axes in the
    window the same biased network docks; without the check the biased axis goes into the insertion."""
    never_fitted = run_simulation(_axis_bias_config(1e-6, 2), trials=2, seed=2024, perception="noisy")
    for r in never_fitted:
        assert r.stage == "aborted" and r.stopped and not r.contact["checks"], (r.outcome, r.reason)
        assert "pre-insertion gate failed" in r.reason and any(
            "axis network alone" in e["reason"] for e in r.gate["events"] if not e["ok"]), r.reason
    fitted = run_simulation(_axis_bias_config(0.3, 2), trials=2, seed=2024, perception="noisy")
    assert all(r.success for r in fitted), [(r.outcome, r.reason) for r in fitted]
    unchecked = run_simulation(_axis_bias_config(1e-6, 0), trials=2, seed=2024, perception="noisy")
    assert all(r.stage == "done" for r in unchecked)                          # inserted on the network's axis
    assert max(r.axis_err_rad for r in unchecked) > np.radians(5.0)


def test_which_perceptions_fit_the_trocar_model():
    from colibri_dock.perception import fits_trocar

    p = DockConfig().perception
    assert fits_trocar("learned", p) and fits_trocar("render", p)
    assert not fits_trocar("oracle", p) and not fits_trocar("noisy", p)   # the noisy default: one axis source
    p.noisy.fit_axis_prob = 0.2
    p.learned.fit.enabled = False
    assert fits_trocar("noisy", p) and not fits_trocar("learned", p)


def test_the_fit_check_without_a_fitted_window_is_a_config_error():
    from colibri_core.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match="needs planner.axis_fit_min > 0"):
        config_from_dict({"planner": {"gate": {"min_fit_axes": 2}}}, DockConfig, source="dock.yaml")
    ok = config_from_dict({"planner": {"axis_fit_min": 2, "gate": {"min_fit_axes": 2}}}, DockConfig, source="dock.yaml")
    assert ok.planner.gate.min_fit_axes == 2


def _yaml_config(**gate) -> DockConfig:
    from colibri_dock.config import load_dock_config

    cfg = load_dock_config()
    for key, value in gate.items():
        setattr(cfg.planner.gate, key, value)
    return cfg


def _run(cfg: DockConfig, fault: str, indices: list[int]):
    return [run_simulation(cfg, trials=1, seed=2024, perception="noisy", faults=fault, first_index=i)[0]
            for i in indices]


def test_a_hub_a_few_percent_small_caught_once_is_not_trusted_again():
    """The hub 3 % small (the TEP ~1.2 mm deep; the shifted look read it so): the gate catches it,
    but after the retreat a weaker ray depth lets the same hub pass and it goes in off the lumen
    (seed 2024's trials 4 and 12: lumen pushes). Distrusted after the contradiction, the retries
    take the rays' depth alone and dock, nothing touched."""
    before = _run(_yaml_config(rays_after_hub_contradiction=False), "hub_scale:0.97", [4, 12])
    assert any(r.violations for r in before), [(r.outcome, r.reason) for r in before]
    for r in _run(_yaml_config(), "hub_scale:0.97", [4, 12]):
        assert r.success and not r.violations and not r.contact["checks"], (r.index, r.outcome, r.reason)
        failed = [e for e in r.gate["events"] if not e["ok"]]
        assert failed and failed[0].get("hub_contradicted"), r.gate["events"]
        assert r.gate["events"][-1]["ok"] and r.gate["events"][-1].get("hub_distrusted"), r.gate["events"][-1]


def _fit_tilt_config(fit_turn_views: int) -> DockConfig:
    """The yaml's planner with the trocar-model fit on 30 % of the frames, exact where it is right."""
    cfg = _yaml_config(fit_turn_views=fit_turn_views)
    n = cfg.perception.noisy
    n.fit_axis_prob, n.fit_axis_sigma_rad, n.fit_axis_bias_sigma_rad = 0.3, 0.005, 0.0
    return cfg


def test_a_fit_wrong_from_the_views_near_the_axis_is_never_inserted_on():
    """``fit_tilt:15``: the fit's axis 15 deg towards the line of sight from the first views (near
    the axis), right from the views the alignment turns the camera to (render trial 2029/6). The
    fit's axes compared in groups of 10 views, as the network's, the gate never compares them and the
    tool goes in ~14 deg off; in groups of 4 (the yaml) the turn is seen: clean aborts, nothing touched.
    Without the fault the same planner docks them."""
    unchecked = run_simulation(_fit_tilt_config(10), trials=6, seed=2024, perception="noisy", faults="fit_tilt:15")
    assert any(r.stage == "done" and r.axis_err_rad > np.radians(10.0) for r in unchecked), \
        [(r.outcome, r.axis_err_rad) for r in unchecked]
    for r in run_simulation(_fit_tilt_config(4), trials=6, seed=2024, perception="noisy", faults="fit_tilt:15"):
        assert r.stage == "aborted" and r.stopped and not r.contact["checks"], (r.index, r.outcome, r.reason)
        assert "pre-insertion gate failed" in r.reason, r.reason
    clean = run_simulation(_fit_tilt_config(4), trials=6, seed=2024, perception="noisy")
    assert all(r.success for r in clean), [(r.outcome, r.reason) for r in clean]


def test_a_flipped_axis_is_refused_with_the_networks_wider_limit():
    """``axis_flip`` (the network's and the fit's axes mirrored about the viewing ray) with the yaml's
    gate, the fit on 30 % of the frames and the network's axes held to 10 deg only: it turns with the
    view by twice the view's change, so it is still a clean abort with nothing touched."""
    cfg = _fit_tilt_config(4)
    cfg.planner.gate.max_net_axis_spread_rad = np.radians(10.0)
    for r in run_simulation(cfg, trials=4, seed=2024, perception="noisy", faults="axis_flip"):
        assert r.stage == "aborted" and r.stopped and not r.contact["checks"], (r.index, r.outcome, r.reason)
