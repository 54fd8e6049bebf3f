"""`colibri-dock run` end to end against the simulated robot over a pty, operator enable,
interrupted runs, and the cameras."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from colibri_dock.cli import app


@pytest.fixture()
def sim_robot_url():
    from colibri_dock.robot.sim_server import start_sim_robot

    h = start_sim_robot("pty", in_thread=True)
    yield h.url
    h.stop()


def test_run_docks_against_sim_robot_and_logs_every_cycle(sim_robot_url, tmp_path):
    log = tmp_path / "run.jsonl"
    r = CliRunner().invoke(app, ["run", "--port", sim_robot_url, "--camera", "sim:3:1", "--perception", "oracle",
                                 "--assume-enabled", "--home", "--log", str(log), "--max-time", "40"])
    assert r.exit_code == 0, r.output
    assert "docked" in r.output
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    head = recs[0]
    assert head["type"] == "header" and head["source"] == "run"
    assert len(head["config_sha256"]) == 64 and len(head["calibration"]["camera_sha256"]) == 64
    assert len(head["calibration"]["hand_eye_sha256"]) == 64 and head["software_version"]
    cycles = [x for x in recs if x["type"] == "cycle"]
    assert len(cycles) > 30
    for key in ("t", "frame_time", "estimate", "stage", "command", "q", "robot", "plan"):
        assert key in cycles[10], key
    assert recs[-1]["type"] == "end" and recs[-1]["outcome"] == "docked"
    assert any(x["type"] == "event" and x["kind"] == "stop" for x in recs)
    # the tip seen in the frames corrects the hand-eye; each correction is logged with the new transform
    he = [x for x in recs if x["type"] == "event" and x["kind"] == "hand_eye"]
    assert he and he[-1]["tip"]["state"] == "corrected" and np.asarray(he[-1]["T_tool_cam"]).shape == (4, 4)
    assert any(c["estimate"] and c["estimate"]["tip_px"] for c in cycles)
    assert {c["stage"] for c in cycles} >= {"acquire", "align_axis", "approach", "insert"}
    # the log replays
    r = CliRunner().invoke(app, ["replay", str(log)])
    assert r.exit_code == 0 and "outcome: docked" in r.output
    # ... and re-plans: the logged inputs through a fresh planner give every logged command again
    r = CliRunner().invoke(app, ["replay", str(log), "--replan"])
    assert r.exit_code == 0, r.output
    assert f"re-planned {len(cycles)} cycles: {len(cycles)} commands identical" in r.output
    # logs are never overwritten
    r = CliRunner().invoke(app, ["run", "--port", sim_robot_url, "--camera", "sim", "--assume-enabled",
                                 "--log", str(log)])
    assert r.exit_code == 2 and "exists" in r.output


def test_run_without_terminal_refuses_to_move(tmp_path):
    r = CliRunner().invoke(app, ["run", "--port", "/dev/null", "--camera", "sim", "--log", str(tmp_path / "x.jsonl")])
    assert r.exit_code == 2 and "refusing to move" in r.output
    assert not (tmp_path / "x.jsonl").exists()


def test_run_oracle_needs_sim_camera():
    r = CliRunner().invoke(app, ["run", "--port", "/dev/null", "--camera", "0", "--perception", "oracle",
                                 "--assume-enabled"])
    assert r.exit_code == 2 and "sim" in r.output


def test_interrupted_run_keeps_log_and_ends_in_commanded_stop(tmp_path):
    from colibri_core.kinematics import Kinematics
    from colibri_dock.clock import SimClock
    from colibri_dock.config import DockConfig
    from colibri_dock.logging_jsonl import JsonlLogger, read_log
    from colibri_dock.perception.oracle import OraclePerception
    from colibri_dock.planning import StagedPlanner
    from colibri_dock.planning.limits import PlannerLimits
    from colibri_dock.robot.sim_robot import SimRobot
    from colibri_dock.runtime import OperatorEnable, RigOptions, RigRuntime
    from colibri_dock.safety import SafetyLayer
    from colibri_dock.sim.scene import SimScene
    from colibri_dock.sim.trial import load_sim_setup
    from colibri_dock.sim.world import sample_trial
    from colibri_dock.stack import DockStack

    cfg = DockConfig()
    camera, geometry, robot_cfg, T = load_sim_setup(cfg)
    kin = Kinematics(robot_cfg)
    spec = sample_trial(cfg.sim, kin, camera, geometry, T, seed=2, index=0)
    clock = SimClock()
    robot = SimRobot(config=robot_cfg, clock=clock)
    robot.connect()
    robot.enable(True)
    robot.home()
    robot.move_to(spec.q_start)
    robot.wait_idle()

    class InterruptingScene(SimScene):
        n = 0

        def truth(self, q, now):
            self.n += 1
            if self.n == 60:  # mid-motion
                raise KeyboardInterrupt
            return super().truth(q, now)

    safety = SafetyLayer(robot, cfg.safety, clock)
    planner = StagedPlanner(cfg, kin, camera, T, geometry.trocar, PlannerLimits.from_safety(safety, kin, 0.07))
    log = tmp_path / "int.jsonl"
    rt = RigRuntime(cfg, DockStack(robot, safety, planner, OraclePerception(camera, geometry.trocar)),
                    RigOptions(scene=InterruptingScene(spec, kin, t0=clock.now()), logger=JsonlLogger(log),
                               operator=OperatorEnable(assume_enabled=True)))
    assert rt.run() == "interrupted"
    recs = read_log(log)
    assert recs[-1]["type"] == "end" and recs[-1]["outcome"] == "interrupted"
    assert recs[-3]["kind"] == "stop"
    assert recs[-2]["kind"] == "drives_off" and recs[-2]["confirmed"] and recs[-1]["drives_off"]
    assert str(rt.drives) == "drives: stopped and disabled"
    moving_cycles = [r for r in recs if r["type"] == "cycle" and r["command"]["kind"] == "velocity"]
    assert moving_cycles  # it was moving when interrupted
    clock.advance(0.5)
    st = robot.state()
    assert not st.moving and not st.fault and not st.enabled  # a controlled stop, drives off, no watchdog


def test_replay_camera_folder_and_video(tmp_path):
    import cv2

    from colibri_dock.cameras import open_camera
    from colibri_dock.cameras.replay_camera import ReplayCamera

    imgs = tmp_path / "frames"
    imgs.mkdir()
    for i in range(3):
        rgb = np.zeros((36, 64, 3), np.uint8)
        rgb[..., 0] = 200  # red in RGB
        rgb[0, i] = 255
        cv2.imwrite(str(imgs / f"{i:03d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cam = open_camera(str(imgs))
    frames = list(cam)
    assert [f.index for f in frames] == [0, 1, 2]
    assert frames[0].rgb.shape == (36, 64, 3) and frames[0].rgb[5, 5, 0] == 200 and frames[0].rgb[5, 5, 2] == 0
    assert frames[1].timestamp == pytest.approx(1 / 30)
    video = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 36))
    for f in frames:
        w.write(cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
    w.release()
    cam = ReplayCamera(video)
    got = list(cam)
    assert len(got) == 3 and got[2].timestamp == pytest.approx(0.2)
    assert abs(int(got[0].rgb[5, 5, 0]) - 200) < 12
    with pytest.raises(Exception, match="no such file"):
        ReplayCamera(tmp_path / "missing")
