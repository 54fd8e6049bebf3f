"""benchmarks/dock_refit_noisy.py: the re-fit compares each estimate with the truth at its capture
pose (an oracle's estimates then have no TEP error, also while the camera moves)."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from colibri_dock.cli import app

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def refit(benchmark_module):
    return benchmark_module("dock_refit_noisy")


def test_oracle_estimates_match_the_truth_at_their_capture_pose(tmp_path, refit):
    logs = tmp_path / "logs"
    r = CliRunner().invoke(app, ["sim", "--trials", "2", "--seed", "3", "--perception", "oracle",
                                 "--log-dir", str(logs)])
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in (logs / "trial_0000.jsonl").read_text().splitlines()]
    moving = [x for x in rows if x.get("type") == "cycle" and x["robot"]["moving"]
              and (x.get("estimate") or {}).get("found")]
    assert len(moving) > 10   # estimates taken while the camera moved (the case a one-cycle offset shows in)
    m = refit.measure(logs, hidden_px=8.0)
    assert m["found"] > 50
    assert m["tep_px_median"] < 0.01 and m["tep_sigma_px"] < 0.01, m
    # the axis window at the insertion, placed in the base frame at the capture joints: exact too
    w = m["axis_window"]
    assert w["all"]["n"] >= 1 and w["all"]["max"] < 0.01, w["all"]
    assert w["fit_only"]["n"] == 0   # an oracle's axes are not the trocar-model fit's
    assert set(m["axis_by_source"]) == {"unknown"}


def test_the_truth_is_projected_with_the_camera_the_run_used(tmp_path, refit):
    import yaml

    cfg = yaml.safe_load((ROOT / "configs" / "dock" / "default.yaml").read_text())
    cfg["files"]["camera"] = str(ROOT / "benchmarks" / "configs" / "camera_shifted.yaml")   # 1655 px, not 1812
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    logs = tmp_path / "logs"
    r = CliRunner().invoke(app, ["sim", "-c", str(tmp_path / "c.yaml"), "--trials", "1", "--seed", "3",
                                 "--perception", "oracle", "--log-dir", str(logs)])
    assert r.exit_code == 0, r.output
    m = refit.measure(logs, hidden_px=8.0)
    assert m["found"] > 20 and m["tep_px_median"] < 0.01, m   # the bundled camera's projection: ~20 px off


def test_the_fit_only_window_mean_uses_the_fitted_axes_alone(refit):
    from colibri_core.rotations import perpendicular_basis

    true = np.array([0.0, 0.0, 1.0])
    e1, _ = perpendicular_basis(true)
    off = np.cos(np.radians(5)) * true + np.sin(np.radians(5)) * e1   # the network's axes: 5 deg off
    window = [("net", off, true)] * 6 + [("fit", true, true)] * 2
    errors = refit._window_errors(window, fit_min=2)
    assert errors["fitted"] == 2 and errors["all_deg"] > 4.0
    assert errors["fit_only_deg"] < 1e-6
    assert refit._window_errors(window, fit_min=3)["fit_only_deg"] is None


def test_the_refit_models_the_fit_axes_apart_from_the_network_s(refit):
    from colibri_core.rotations import perpendicular_basis

    true = np.array([0.0, 0.0, 1.0])
    e1, e2 = perpendicular_basis(true)
    tilt = lambda deg, e: np.cos(np.radians(deg)) * true + np.sin(np.radians(deg)) * e  # noqa: E731
    # per trial: network axes 4 deg off one way (a bias), fitted axes exact
    trials = [{"axes": [(tilt(4, e1 if k % 2 else e2), true)] * 6 + [(true, true)] * 3,
               "sources": ["net"] * 6 + ["fit"] * 3} for k in range(4)]
    net_bias, net_scatter, _ = refit._axis_split(trials, fitted=False)
    fit_bias, fit_scatter, _ = refit._axis_split(trials, fitted=True)
    assert np.degrees(net_bias) > 2.0 and net_scatter < 1e-9
    assert fit_bias < 1e-9 and fit_scatter < 1e-9
    mixed_bias, _, _ = refit._axis_split(trials)   # both alike: the bias diluted
    assert mixed_bias < net_bias
