"""The live view: the address, the one-slot buffer, the publisher in a simulated docking, the
read-only server, dropped (never queued) frames, and the --view flags."""

import ast
import json
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from colibri_dock.cli import app
from colibri_dock.config import DockConfig
from colibri_dock.sim.trial import run_simulation
from colibri_dock.view import LatestSlot, ViewPublisher, ViewServer, parse_view_address
from colibri_dock.view.server import banner

VIEW_DIR = Path(__file__).resolve().parents[3] / "colibri_dock" / "view"


def test_view_address_defaults_to_loopback():
    assert parse_view_address("8080") == ("127.0.0.1", 8080)
    assert parse_view_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_view_address("localhost:0") == ("localhost", 0)
    assert parse_view_address("[::1]:8080") == ("::1", 8080)
    assert parse_view_address(":8081") == ("127.0.0.1", 8081)
    for bad in ("abc", "host:", "1:2:x", "70000", "-1"):
        with pytest.raises(ValueError, match="--view"):
            parse_view_address(bad)


def test_slot_overwrites_and_never_queues():
    slot = LatestSlot()
    for i in range(100):
        slot.put(i)
    assert slot.get() == (100, 99)
    assert slot.wait_newer(100, 0.01) == (100, 99)  # nothing newer: returns the same after the timeout
    got = []
    reader = threading.Thread(target=lambda: got.append(slot.wait_newer(100, 5.0)))
    reader.start()
    slot.put("new")
    reader.join(5.0)
    assert got == [(101, "new")]


@pytest.fixture(scope="module")
def docking_states():
    """Every cycle's published state (max_rate 0: no throttle) of one noisy simulated docking."""
    pub = ViewPublisher(max_rate_hz=0)
    states = []
    slot_put = pub.slot.put

    def keep(snap):
        states.append(snap)
        return slot_put(snap)

    pub.slot.put = keep
    res = run_simulation(DockConfig(), 1, 4, perception="noisy", observer=pub)[0]
    assert pub.error is None
    return res, states, pub


def test_publisher_follows_a_simulated_docking(docking_states):
    from colibri_dock.view.server import view_state

    res, snaps, pub = docking_states
    assert res.success and pub.calls == res.cycles == len(snaps)
    states = [view_state(s, i) for i, s in enumerate(snaps)]
    stages = list(dict.fromkeys(s["stage"] for s in states))
    assert stages[0] == "acquire" and stages[-1] == "done" and "approach" in stages
    assert all(s["banner"] == "ENABLED" for s in states)
    late = [s for s in states if s["stage"] == "approach"]
    d = [s["distance_mm"] for s in late]
    assert d[-1] < d[0] - 2.0  # the distance to the TEP shrinks while approaching
    # the planner's TEP in the view is where the truth projects (within the estimate's error)
    from colibri_core.transforms import invert_T
    from colibri_dock.view.publisher import derive

    s, snap = late[-1], snaps[states.index(late[-1])]
    T_cam_trocar = derive(snap)["world"][0]
    true_px = snap.camera.project(T_cam_trocar[:3, 3][None])[0]
    assert np.hypot(*(np.array(s["geometry"]["tep_target_px"]) - true_px)) < 15.0
    assert len(s["geometry"]["axis_px"]) > 2 and s["geometry"]["tep_cov_px"] is not None
    # the predicted tip is where the hand-eye in use puts the tool origin
    T_base_cam = derive(snap)["T_base_cam"]
    tip_cam = invert_T(T_base_cam)[:3, :3] @ np.array(s["tip_base"]) + invert_T(T_base_cam)[:3, 3]
    np.testing.assert_allclose(s["geometry"]["tip_predicted_px"], snap.camera.project(tip_cam[None])[0], atol=1e-6)
    p = states[len(states) // 2]["perception"]
    assert 20.0 < p["rate_hz"] <= 31.0 and p["latency_ms"] > 0 and p["since_good_s"] is not None
    assert all(0.0 <= x["stage_progress"] <= 1.0 for x in states if x["stage_progress"] is not None)


def test_publisher_throttles_and_a_broken_view_never_stops_the_loop(docking_states):
    res, _, _ = docking_states
    pub = ViewPublisher(max_rate_hz=1e-6)  # the first cycle, then only stage changes
    stages = []
    pub.slot.put = lambda snap: stages.append(snap.state["stage"])
    again = run_simulation(DockConfig(), 1, 4, perception="noisy", observer=pub)[0]
    assert again.success and pub.calls == again.cycles and pub.published == len(stages)
    assert stages == ["acquire", "align_axis", "align_xy", "approach", "insert", "done"]
    broken = ViewPublisher()
    broken._snapshot = None  # any failure inside the view
    third = run_simulation(DockConfig(), 1, 4, perception="noisy", observer=broken)[0]
    assert third.success and third.cycles == res.cycles and broken.error.startswith("TypeError")


def test_last_refusal_and_fault_banner_after_a_safety_violation():
    from colibri_dock.view.server import view_state

    pub = ViewPublisher(max_rate_hz=0)
    res = run_simulation(DockConfig(), 1, 3, perception="oracle", faults="overspeed@1.5", observer=pub)[0]
    assert "velocity" in res.violations
    state = view_state(pub.slot.get()[1], 1)
    assert state["banner"] == "FAULT" and state["stage"] == "aborted"
    assert state["safety"]["last_refusal"]["check"] == "velocity" and state["safety"]["fault"]
    assert banner({"enabled": True, "robot": {"enabled": True}, "safety": {}}) == "ENABLED"
    assert banner({"enabled": False, "robot": {"enabled": True}, "safety": {}}) == "DISABLED"
    assert banner({"enabled": True, "robot": {"enabled": True, "estop": True}, "safety": {}}) == "FAULT"


def _get(url: str, method: str = "GET", data: bytes | None = None):
    req = urllib.request.Request(url, method=method, data=data)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def test_server_is_read_only_and_serves_state_and_frames(docking_states):
    import cv2

    _, snaps, _ = docking_states
    slot = LatestSlot()
    slot.put(snaps[len(snaps) // 2])
    with ViewServer(slot, "127.0.0.1", 0) as server:
        assert server.host == "127.0.0.1"
        code, head, body = _get(server.url)
        assert code == 200 and head["Content-Type"].startswith("text/html") and b"/state.json" in body
        code, _, body = _get(server.url + "state.json")
        state = json.loads(body)
        assert code == 200 and state["seq"] == 1 and state["stage"] == snaps[len(snaps) // 2].state["stage"]
        code, head, body = _get(server.url + "frame.jpg")
        img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        assert code == 200 and head["X-Seq"] == "1" and img.shape == (540, 960, 3)
        assert _get(server.url + "state.json", "HEAD")[2] == b""
        assert _get(server.url + "enable")[0] == 404
        for method in ("POST", "PUT", "DELETE", "PATCH", "OPTIONS"):
            for path in ("", "state.json", "enable", "frame.jpg"):
                code, head, _ = _get(server.url + path, method, data=b'{"enabled": true}' if method != "OPTIONS"
                                     else None)
                assert code == 405 and head["Allow"] == "GET, HEAD", (method, path)
        assert slot.get()[0] == 1  # nothing a request did reached the buffer


def test_the_view_package_holds_nothing_that_can_move_the_robot():
    from colibri_dock.view.page import PAGE_HTML

    for path in VIEW_DIR.glob("*.py"):
        tree = ast.parse(path.read_text())
        names = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        names |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert not any(m and (m.startswith("colibri_dock.robot") or m == "colibri_dock.safety") for m in names), path
    low = PAGE_HTML.lower()
    assert "<form" not in low and "<button" not in low and "method:" not in low and "post" not in low
    assert "http://" not in low and "https://" not in low and "src=\"http" not in low  # no CDN, no download


def test_a_blocked_encoder_never_blocks_the_loop_and_drops_frames(docking_states, monkeypatch):
    import cv2

    from colibri_dock.view import server as server_mod

    _, snaps, _ = docking_states
    gate, entered = threading.Event(), threading.Event()
    real = cv2.imencode

    def slow_imencode(*a, **k):
        entered.set()
        gate.wait(10.0)
        return real(*a, **k)

    monkeypatch.setattr(cv2, "imencode", slow_imencode)
    slot = LatestSlot()
    slot.put(snaps[0])
    cache = server_mod.ViewCache(slot, fps=0)
    viewer = threading.Thread(target=cache.jpeg, daemon=True)
    viewer.start()
    assert entered.wait(10.0)  # a viewer is stuck inside the encoder ...
    loop = threading.Thread(target=lambda: [slot.put(s) for s in snaps[1:]], daemon=True)
    loop.start()
    loop.join(10.0)
    assert not loop.is_alive() and slot.get()[0] == len(snaps)  # ... and the loop published every cycle
    gate.set()
    viewer.join(10.0)
    seq, _ = cache.jpeg()
    assert seq == len(snaps) and cache.encoded == 2  # the next frame is the newest: the rest were dropped


def test_cli_view_flags(tmp_path):
    r = CliRunner().invoke(app, ["sim", "-n", "1", "--seed", "4", "--view", "127.0.0.1:0", "--view-speed", "0"])
    assert r.exit_code == 0, r.output
    assert "view: http://127.0.0.1:" in r.output and "(read-only)" in r.output
    r = CliRunner().invoke(app, ["sim", "-n", "1", "--view", "nope"])
    assert r.exit_code == 2 and "--view 'nope'" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(app, ["sim", "-n", "1", "--record-frames"])
    assert r.exit_code == 2 and "--log-dir" in r.output
    r = CliRunner().invoke(app, ["run", "--port", "/dev/null", "--camera", "sim", "--assume-enabled",
                                 "--log", str(tmp_path / "x.jsonl"), "--view", "1.2.3:x"])
    assert r.exit_code == 2 and "--view" in r.output and "Traceback" not in r.output


def test_rig_runtime_calls_its_observer_once_per_cycle_with_the_operator_enable():
    from colibri_core.kinematics import Kinematics
    from colibri_dock.clock import SimClock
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
    from colibri_dock.view.server import view_state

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
    safety = SafetyLayer(robot, cfg.safety, clock)
    planner = StagedPlanner(cfg, kin, camera, T, geometry.trocar, PlannerLimits.from_safety(safety, kin, 0.07))
    scene = SimScene(spec, kin, t0=clock.now())
    operator = OperatorEnable(assume_enabled=True)
    pub = ViewPublisher(max_rate_hz=0, scene=scene)
    banners = []

    def observer(**cycle):
        pub(**cycle)
        banners.append(view_state(pub.slot.get()[1], 1)["banner"])
        if len(banners) == 15:
            operator.enabled = False  # the operator releases the enable (SPACE)

    rt = RigRuntime(cfg, DockStack(robot, safety, planner, OraclePerception(camera, geometry.trocar)),
                    RigOptions(scene=scene, operator=operator, max_time_s=1.0, observer=observer))
    assert rt.run() == "stopped"
    assert pub.error is None and pub.calls == rt.cycles == len(banners) > 20
    assert set(banners[:15]) == {"ENABLED"} and set(banners[16:]) == {"DISABLED"}
    state = view_state(pub.slot.get()[1], 1)
    assert not state["enabled"] and state["geometry"]["tep_seen_px"] is not None
    assert pub.slot.get()[1].world is not None  # the sim scene's world: a drawn picture


def test_run_cli_serves_the_view_against_the_sim_robot(tmp_path):
    from colibri_dock.robot.sim_server import start_sim_robot

    h = start_sim_robot("pty", in_thread=True)
    try:
        log = tmp_path / "run.jsonl"
        r = CliRunner().invoke(app, ["run", "--port", h.url, "--camera", "sim:3:1", "--perception", "oracle",
                                     "--assume-enabled", "--home", "--log", str(log), "--max-time", "3",
                                     "--view", "127.0.0.1:0", "--record-frames"])
    finally:
        h.stop()
    assert r.exit_code == 1 and "stopped: time limit" in r.output, r.output  # the time limit, not a failure
    assert "view: http://127.0.0.1:" in r.output and "warning" not in r.output
    assert "recorded 0 frames" in r.output  # oracle perception: no camera frames to record
