"""``colibri-dock replay LOG --replan`` (colibri_dock/replan.py): a log's cycles through a fresh
planner again give the logged commands, for a docking, a safety violation, a fault-corrupted
command; another config shows where it would have differed; a tampered or old log is told."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from colibri_dock.cli import app
from colibri_dock.config import DockConfig
from colibri_dock.perception.base import Estimate
from colibri_dock.replan import estimate_from_json, replan_log
from colibri_dock.sim.trial import run_simulation


@pytest.fixture(scope="module")
def logs(module_tmp):
    root = module_tmp("replan")
    docked = run_simulation(DockConfig(), 1, 2024, perception="noisy", log_dir=root / "docked")[0]
    over = run_simulation(DockConfig(), 1, 77, perception="noisy", faults="overspeed@1.5", log_dir=root / "over")[0]
    assert docked.outcome == "docked" and over.outcome == "violation"
    return {"docked": root / "docked" / "trial_0000.jsonl", "over": root / "over" / "trial_0000.jsonl",
            "root": root}


def _records(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


@pytest.mark.parametrize("name", ["docked", "over"])
def test_the_logs_inputs_give_the_logged_commands_again(logs, name):
    res = replan_log(logs[name])
    assert res.cycles > 20 and res.identical == res.cycles and res.first_difference is None
    assert res.stages_replanned == res.stages_logged
    assert res.stages_logged[-1][1] == ("done" if name == "docked" else "aborted")
    if name == "over":   # the injected overspeed changed what was sent; the planner's own command is logged
        cycles = [r for r in _records(logs[name]) if r["type"] == "cycle"]
        assert any("planned" in c and c["planned"] != c["command"] for c in cycles)


def test_on_cycle_sees_every_cycle_with_the_planners_estimate(logs):
    """The hook the open-loop depth benchmark reads: once per cycle, the planner after that cycle,
    whose TEP estimate is the one the log recorded."""
    from colibri_dock.replan import replan
    from colibri_dock.replay import load_run

    run, seen = load_run(logs["docked"]), []
    replan(run, on_cycle=lambda rec, planner: seen.append((rec, planner.tep_base)))
    assert len(seen) == len(run["cycles"])
    logged = [(np.asarray(r["plan"]["tep_base"]), tep) for r, tep in seen if (r.get("plan") or {}).get("tep_base")]
    assert len(logged) > 20
    assert all(tep is not None and np.allclose(want, tep) for want, tep in logged)


def test_cli_replan_says_identical_and_exits_0(logs):
    r = CliRunner().invoke(app, ["replay", str(logs["docked"]), "--replan"])
    assert r.exit_code == 0, r.output
    assert "commands identical to the log's" in r.output and "first difference" not in r.output


def test_another_config_shows_the_first_difference(logs, tmp_path):
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(yaml.safe_dump({"planner": {"gain_zero": 5.0, "gain_inf": 3.0}}))   # a slower servo
    r = CliRunner().invoke(app, ["replay", str(logs["docked"]), "--replan", "--config", str(cfg)])
    assert r.exit_code == 0, r.output   # a what-if: differences are its answer, not an error
    assert "first difference at cycle" in r.output


def test_a_tampered_log_is_a_failure_with_one_error_line(logs, tmp_path):
    recs = _records(logs["docked"])
    cycles = [r for r in recs if r["type"] == "cycle" and (r.get("estimate") or {}).get("found")]
    cycles[len(cycles) // 2]["estimate"]["tep_px"][0] += 40.0   # not what the planner saw
    bad = tmp_path / "tampered.jsonl"
    bad.write_text("".join(json.dumps(r) + "\n" for r in recs))
    r = CliRunner().invoke(app, ["replay", str(bad), "--replan"])
    assert r.exit_code == 1
    errors = [x for x in r.output.splitlines() if x.startswith("error:")]
    assert len(errors) == 1 and "differ" in errors[0] and "Traceback" not in r.output


def test_a_log_without_now_cannot_be_replanned(logs, tmp_path):
    recs = _records(logs["docked"])
    for r in recs:
        r.pop("now", None)
    old = tmp_path / "old.jsonl"
    old.write_text("".join(json.dumps(r) + "\n" for r in recs))
    r = CliRunner().invoke(app, ["replay", str(old), "--replan"])
    assert r.exit_code == 2 and "has no 'now'" in r.output and "Traceback" not in r.output


def test_estimate_json_round_trip_keeps_what_the_planner_reads():
    est = Estimate(found=True, timestamp=1.25, tep_px=np.array([10.5, 20.25]), axis_cam=np.array([0.0, 0.6, -0.8]),
                   confidence=0.7, hub_major_px=41.5, frame_index=3, tip_px=np.array([640.0, 700.0]),
                   extra={"hub_refused": "defocused (blur 9 px)", "other": 1})
    back = estimate_from_json(json.loads(json.dumps(est.to_json())))
    assert back.to_json() == est.to_json() and back.extra == {"hub_refused": "defocused (blur 9 px)"}
    assert estimate_from_json(None) is None


def test_a_cycle_without_its_inputs_is_one_line_not_a_traceback(logs, tmp_path):
    recs = _records(logs["docked"])
    cycles = [r for r in recs if r["type"] == "cycle" and r.get("estimate")]
    del cycles[3]["estimate"]["found"]
    cycles[5]["q"] = None
    bad = tmp_path / "broken.jsonl"
    bad.write_text("".join(json.dumps(r) + "\n" for r in recs))
    r = CliRunner().invoke(app, ["replay", str(bad), "--replan"])
    assert r.exit_code == 2 and "cannot be re-planned" in r.output and "Traceback" not in r.output


def test_a_config_naming_a_missing_file_is_one_line(logs, tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(yaml.safe_dump({"files": {"trocar": str(tmp_path / "missing_trocar.yaml")}}))
    r = CliRunner().invoke(app, ["replay", str(logs["docked"]), "--replan", "--config", str(cfg)])
    assert r.exit_code == 2 and "missing_trocar.yaml" in r.output and "Traceback" not in r.output


def test_a_learned_logs_hub_sizes_follow_another_hub_scale(logs, tmp_path):
    """A hub_scale recalibration screened on old logs: the learned perception logged its hub sizes
    times the logged scale, so re-planning with another one rescales them (the hub depths move by
    the inverse ratio); a noisy log's hub sizes are not the learned fit's and stay as logged."""
    from colibri_core.config import config_from_dict, deep_update, dump_config
    from colibri_dock.replan import header_config, hub_rescale, replan
    from colibri_dock.replay import load_run

    recs = _records(logs["docked"])
    recs[0]["perception"] = "render"
    learned = tmp_path / "learned.jsonl"
    learned.write_text("".join(json.dumps(r) + "\n" for r in recs))
    noisy_run, learned_run = load_run(logs["docked"]), load_run(learned)
    base = header_config(learned_run)
    scale = base.perception.learned.hub_scale * 1.05
    change = {"perception": {"learned": {"hub_scale": scale}}}
    cfg = config_from_dict(deep_update(dump_config(base), change), DockConfig)
    assert hub_rescale(learned_run, cfg) == pytest.approx(1.05)
    assert hub_rescale(noisy_run, cfg) == 1.0 and hub_rescale(learned_run, base) == 1.0
    old_schema = load_run(learned)
    old_schema["header"]["config"]["perception"]["learned"]["retired_key"] = 1   # not today's schema
    assert hub_rescale(old_schema, cfg) == pytest.approx(1.05)                  # its scale still read

    def hub_points(run, config):
        """Per cycle with hub depths: the mean hub point and the camera centre of that cycle."""
        out = []

        def on_cycle(rec, planner):
            if (hub := planner.points.hub_only()) is not None:
                out.append((np.asarray(hub[0]), planner.T_base_cam(np.asarray(rec["q"], float))[:3, 3]))
        replan(run, config, on_cycle=on_cycle)
        return out

    logged, rescaled = hub_points(learned_run, base), hub_points(learned_run, cfg)
    assert len(logged) > 10 and len(rescaled) == len(logged)
    (p0, o0), (p1, o1) = logged[0], rescaled[0]   # the first hub depth alone: distance ~ 1 / size
    assert np.allclose(o0, o1)
    assert np.linalg.norm(p1 - o1) / np.linalg.norm(p0 - o0) == pytest.approx(1 / 1.05, rel=2e-3)
    same = zip(hub_points(noisy_run, cfg), hub_points(noisy_run, base), strict=True)
    assert all(np.allclose(a[0], b[0]) for a, b in same)
