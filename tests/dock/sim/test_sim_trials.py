"""Closed-loop docking simulation: oracle trials all dock, noisy + calibration error stays high,
each injected fault fires its safety check and ends in a commanded stop, serial over a pty."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from colibri_dock.cli import app
from colibri_dock.config import DockConfig
from colibri_dock.sim.faults import DockFaults, FaultSpecError
from colibri_dock.sim.metrics import summarize, wilson_interval
from colibri_dock.sim.trial import SimOptions, TrialRunner, load_sim_setup, run_simulation
from colibri_dock.sim.world import sample_trial
from colibri_dock.stack import load_setup


def test_oracle_all_of_20_trials_dock():
    res = run_simulation(DockConfig(), trials=20, seed=11, perception="oracle")
    s = summarize(res)
    assert s["successes"] == 20, s["failures"]
    assert s["safety_violations"] == 0
    assert s["lateral_error_mm"]["max"] < 0.325
    assert all(r.stopped for r in res)
    # the time-optimal reference is a lower bound
    assert all(r.t_dock_s >= r.t_min_s for r in res)


def test_noisy_perception_with_calibration_error_stays_high():
    cfg = DockConfig()
    cfg.sim.hand_eye_translation_sigma_mm = 0.05
    cfg.sim.hand_eye_rotation_sigma_rad = np.deg2rad(0.1)
    res = run_simulation(cfg, trials=16, seed=5, perception="noisy")
    s = summarize(res)
    assert s["success_rate"] >= 15 / 16, s["failures"]
    assert s["safety_violations"] == 0
    he = [r.spec["hand_eye_error_mm"] for r in res]
    assert np.mean(he) > 0.02  # the planner really ran with a wrong hand-eye


@pytest.mark.parametrize("spec,check", [
    ("overspeed@1.5", "velocity"),
    ("jump@1.5", "workspace"),
    ("noncompliant_ttl@1.5", "ttl"),
    ("deep:12", "insertion_depth"),
    ("stall:z@2", "robot_fault"),
    ("robot_fault@2", "robot_fault"),
    ("link_loss@2", "robot_fault"),
])
def test_each_fault_fires_its_check_and_ends_stopped(spec, check):
    res = run_simulation(DockConfig(), trials=1, seed=3, perception="oracle", faults=spec)[0]
    assert check in res.violations, (res.violations, res.reason)
    assert not res.success and res.outcome == "violation"
    assert res.stage == "aborted"
    if check != "robot_fault":  # a robot that lost its link/latched a fault reports nothing new
        assert res.stopped


@pytest.mark.parametrize("spec", ["robot_fault@0.3", "stall:x@0.0"])
def test_the_bring_up_goes_through_the_safety_layer_and_a_fault_there_ends_the_trial(spec):
    """Homing and the move to the start pose are the safety layer's checked homing and guarded move:
    a device fault on the way is a recorded violation, and the planner never starts."""
    res = run_simulation(DockConfig(), trials=1, seed=3, perception="oracle", faults=spec)[0]
    assert res.outcome == "violation" and "robot_fault" in res.violations and not res.success
    assert res.stage == "bring_up" and res.reason.startswith("bring-up:") and res.stage_times == {}


def test_the_bring_up_ends_at_rest_on_the_start_pose():
    from colibri_dock.clock import SimClock
    from colibri_dock.robot.sim_robot import SimRobot
    from colibri_dock.safety import SafetyLayer
    from colibri_dock.sim.trial import TrialResult, _bring_up

    clock = SimClock()
    robot = SimRobot(clock=clock)
    robot.connect()
    safety = SafetyLayer(robot, DockConfig().safety, clock)
    q_start = np.array([1.0, -2.0, 3.0, 0.05, -0.04])
    assert _bring_up(safety, q_start, TrialResult(index=0, success=False, outcome="aborted"))
    st = safety.state()
    assert not st.moving and np.allclose(st.q, q_start, atol=0.02) and safety.counts() == {}


def test_stale_perception_fault_is_stopped_by_the_safety_layer():
    res = run_simulation(DockConfig(), trials=1, seed=3, perception="oracle", faults="stale@2")[0]
    assert res.safety_events.get("stale:stale_perception", 0) > 0
    # the planner pauses ("trocar lost") or, on the ray, goes on blind, but the faulty loop keeps
    # re-sending the stale command, which the safety layer keeps stopping: no motion until a timeout
    assert res.stage == "aborted" and ("lost" in res.reason or "timed out" in res.reason)
    assert res.stopped and not res.success and not res.violations


def test_fault_spec_errors_are_one_line():
    with pytest.raises(FaultSpecError, match="unknown"):
        DockFaults.parse("warp_drive@2")
    with pytest.raises(FaultSpecError, match="axis"):
        DockFaults.parse("stall")


def test_trial_sampling_is_deterministic_and_in_range():
    cfg = DockConfig()
    camera, geometry, robot_cfg, T = load_sim_setup(cfg)
    from colibri_core.kinematics import Kinematics

    kin = Kinematics(robot_cfg)
    a = sample_trial(cfg.sim, kin, camera, geometry, T, seed=4, index=7)
    b = sample_trial(cfg.sim, kin, camera, geometry, T, seed=4, index=7)
    assert np.array_equal(a.q_start, b.q_start) and np.array_equal(a.T_tool_cam_true, b.T_tool_cam_true)
    for i in range(15):
        s = sample_trial(cfg.sim, kin, camera, geometry, T, seed=4, index=i)
        assert 5.0 <= s.start_distance_mm <= 15.0
        assert s.start_axis_error_rad <= np.deg2rad(20) + 1e-9
        assert kin.within_limits(s.q_start).all() and kin.within_limits(s.q_docked).all()


def test_start_poses_leave_the_tep_in_view_of_the_instrument():
    """Seed 2031's trial 1 drew a start where the shaft covered the trocar (no perception can
    acquire it): the sampler now redraws such starts; the clearance helper measures the cover."""
    from colibri_core.kinematics import Kinematics
    from colibri_core.transforms import invert_T
    from colibri_dock.config import load_dock_config
    from colibri_dock.sim.world import view_clearance

    cfg = load_dock_config()   # the rig's YAML: the trials of the render benchmarks
    camera, geometry, robot_cfg, T = load_sim_setup(cfg)
    kin = Kinematics(robot_cfg)
    hub_r = 0.5 * geometry.trocar.hub_diameter_mm

    def clearance(spec):
        T_base_cam = kin.forward(spec.q_start) @ spec.T_tool_cam_true
        tep_cam = (invert_T(T_base_cam) @ spec.T_base_trocar0)[:3, 3]
        return view_clearance(invert_T(spec.T_tool_cam_true), tep_cam, hub_r, cfg.sim.contact.shaft_mm)

    hidden = sample_trial(cfg.sim.model_copy(update={"start_view_clearance": -np.inf}), kin, camera, geometry, T,
                          seed=2031, index=1)
    assert clearance(hidden) < 0.5            # without the check: the instrument covers the TEP's surroundings
    redrawn = sample_trial(cfg.sim, kin, camera, geometry, T, seed=2031, index=1)
    assert clearance(redrawn) >= cfg.sim.start_view_clearance
    # the helper: a tool looking straight at the TEP with its tip on the line of sight hides it
    T_cam_tool = np.eye(4)
    T_cam_tool[:3, 3] = [0.0, 0.0, 30.0]
    assert view_clearance(T_cam_tool, np.array([0.0, 0.0, 40.0]), hub_r) < 0
    T_cam_tool[:3, 3] = [5.0, 0.0, 30.0]      # 5 mm beside it, the shaft running away from the camera
    assert view_clearance(T_cam_tool, np.array([0.0, 0.0, 40.0]), hub_r) > 1


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(198, 200)
    assert lo == pytest.approx(0.9643, abs=1e-3) and hi == pytest.approx(0.9972, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)


def test_sim_cli_json_and_logs_then_replay(tmp_path):
    runner = CliRunner()
    out = tmp_path / "sim.json"
    logs = tmp_path / "logs"
    r = runner.invoke(app, ["sim", "--trials", "2", "--seed", "1", "--perception", "oracle", "--json", str(out),
                            "--log-dir", str(logs), "--plots", str(tmp_path / "plots")])
    assert r.exit_code == 0, r.output
    assert "success" in r.output and "Wilson" in r.output
    data = json.loads(out.read_text())
    assert data["summary"]["trials"] == 2 and len(data["trials"]) == 2
    assert (tmp_path / "plots" / "sim_summary.png").stat().st_size > 1000
    log = logs / "trial_0000.jsonl"
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert lines[0]["type"] == "header" and lines[-1]["type"] == "end"
    assert {"stage", "q", "command", "estimate", "robot"} <= set(lines[1])
    assert [x["tip"]["sightings"] for x in lines if x.get("kind") == "hand_eye"][:2] == [5, 10]  # logged corrections
    assert data["trials"][0]["tip"]["state"] == "corrected" and data["summary"]["tip_states"] == {"corrected": 2}
    r = runner.invoke(app, ["replay", str(log), "--plots", str(tmp_path / "replay")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "replay" / "trajectory.png").is_file()


def test_sim_cli_bad_input_is_one_line():
    runner = CliRunner()
    r = runner.invoke(app, ["sim", "--trials", "1", "--perception", "psychic"])
    assert r.exit_code == 2 and "--perception" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["sim", "--trials", "1", "--faults", "nope"])
    assert r.exit_code == 2 and "unknown" in r.output


def test_sim_cli_set_overrides_the_config_and_its_errors_are_one_line(tmp_path):
    """``--set KEY=VALUE`` lands in the config the trials run (and log); a bad item is one line, exit 2."""
    runner = CliRunner()
    logs = tmp_path / "logs"
    r = runner.invoke(app, ["sim", "--trials", "1", "--seed", "1", "--perception", "oracle", "--log-dir", str(logs),
                            "--set", "control.rate_hz=20", "--set", "planner.fit_focus_s=1.5"])
    assert r.exit_code == 0, r.output
    header = json.loads((logs / "trial_0000.jsonl").read_text().splitlines()[0])
    assert header["config"]["control"]["rate_hz"] == 20.0 and header["config"]["planner"]["fit_focus_s"] == 1.5
    for item, words in (("control.rate_hz", "KEY=VALUE"), ("sim.render.lok=1", "sim.render.lok"),
                        ("control=3", "control"), ("control.rate_hz=-1", "rate_hz")):
        r = runner.invoke(app, ["sim", "--trials", "1", "--perception", "oracle", "--set", item])
        assert r.exit_code == 2 and words in r.output and "Traceback" not in r.output, (item, r.output)
        assert len(r.output.strip().splitlines()) == 1, r.output


def test_sim_serial_over_pty():
    """Two trials in real time through SerialRobot and a `colibri-dock sim-robot --pty` process."""
    cfg = DockConfig()
    cfg.sim.start_distance_mm = (5.0, 7.0)
    res = run_simulation(cfg, trials=2, seed=2, perception="oracle", robot="serial")
    assert [r.outcome for r in res] == ["docked", "docked"], [(r.outcome, r.reason) for r in res]
    assert all(not r.violations for r in res)


def test_runner_rejects_unknown_robot():
    cfg = DockConfig()
    camera, geometry, robot_cfg, T = load_sim_setup(cfg)
    with pytest.raises(ValueError, match="unknown robot"):
        from colibri_core.kinematics import Kinematics

        TrialRunner(cfg, load_setup(cfg), SimOptions(robot="warp")).run(
            sample_trial(cfg.sim, Kinematics(robot_cfg), camera, geometry, T, seed=0, index=0))


def test_instrument_hiding_the_tep_ends_the_approach_blind():
    """Render trials lose the TEP once the instrument tip's pixel comes within ~10 px of it: the
    tip, on the camera->TEP ray, covers it. On the ray with the depth confirmed, the motion goes on
    blind on the base-frame estimate (the gate checked first); pausing instead waits for a TEP that
    stays hidden until it aborts."""
    cfg = DockConfig()
    cfg.perception.noisy.instrument_hides_px = 8.0
    blind = run_simulation(cfg, trials=3, seed=7, perception="noisy")
    assert all(r.success and not r.violations for r in blind), [r.reason for r in blind]
    assert all(r.safety_events.get("stale:stale_perception", 0) == 0 for r in blind)
    assert all(any(e["ok"] for e in r.gate["events"]) for r in blind)     # the gate passed before the insertion
    cfg.planner.blind_finish_mm = 0.0
    paused = run_simulation(cfg, trials=1, seed=7, perception="noisy")[0]
    assert not paused.success and "trocar lost" in paused.reason and paused.stopped


def test_a_crossing_the_planner_retreated_from_is_not_a_docking():
    """Scored from the planner's end and the tip's last crossing of the entry plane: the shifted
    look's trial 14 (seed 2029) crossed inside the lumen on its approach, the gate's watch then
    retreated it and it aborted later: an abort, not a docking (it had been counted docked)."""
    from colibri_dock.sim.trial import trial_outcome

    assert trial_outcome(True, True, True, False, "aborted") == (True, "docked")
    assert trial_outcome(True, True, False, False, "aborted") == (False, "aborted")   # crossed, then retreated
    assert trial_outcome(False, True, True, False, "aborted") == (False, "missed")    # inserted beside / tilted
    assert trial_outcome(True, True, True, True, "aborted") == (False, "violation")
    assert trial_outcome(False, False, False, False, "timeout") == (False, "timeout")
    assert trial_outcome(False, True, False, False, "timeout") == (False, "timeout")
