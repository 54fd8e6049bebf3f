"""``calibrate record``: the pose-set generator and recording against the in-process simulated
robot with a synthetic camera that renders the board from the robot's true pose."""

from __future__ import annotations

import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.kinematics import Kinematics
from colibri_core.transforms import load_transform_yaml
from colibri_dock.calibration.board import BoardSpec
from colibri_dock.calibration.hand_eye import calibrate_hand_eye, load_views, pose_diversity, transform_error
from colibri_dock.calibration.poses import read_pose_records
from colibri_dock.calibration.record import RecordError, default_target, record_calibration, recording_poses
from colibri_dock.calibration.synthetic import BoardRenderer, SyntheticBoardCamera, place_board
from colibri_dock.cameras.base import CameraError
from colibri_dock.clock import SimClock
from colibri_dock.robot.sim_robot import SimRobot

SPEC = BoardSpec.parse("charuco:11x7:2.5:1.8:DICT_4X4_50")


@pytest.fixture(scope="module")
def camera_model() -> CameraModel:
    return CameraModel.from_yaml(default_config_path("camera.yaml")).scaled(640, 360)


@pytest.fixture(scope="module")
def T_tool_cam() -> np.ndarray:
    return load_transform_yaml(default_config_path("hand_eye.yaml"))


def test_pose_set_spans_both_tilt_axes_within_limits(T_tool_cam):
    kin = Kinematics()
    qs = recording_poses(kin, T_tool_cam, n_poses=25, tilt_max_rad=0.45)
    np.testing.assert_array_equal(qs, recording_poses(kin, T_tool_cam, n_poses=25, tilt_max_rad=0.45))  # pure
    Q = np.array(qs)
    assert Q.shape == (25, 5)
    assert all(kin.within_limits(q).all() for q in qs)
    for axis in (3, 4):  # both tilts, both signs, a good part of the requested range
        assert Q[:, axis].min() < -0.25 and Q[:, axis].max() > 0.25
    assert abs(np.corrcoef(Q[:, 3], Q[:, 4])[0, 1]) < 0.3  # not one combined direction
    assert np.ptp(Q[:, 2]) > 4.0  # insertion varies too
    assert not pose_diversity([kin.forward(q) for q in qs]).degenerate
    # every pose looks at the target: the optical axis passes within the aim spread of it
    target = default_target(kin, T_tool_cam)
    for q in qs:
        T = kin.forward(q) @ T_tool_cam
        d = target - T[:3, 3]
        miss = np.linalg.norm(d - (d @ T[:3, 2]) * T[:3, 2])
        assert miss < 3.0 * np.sqrt(2) + 1e-6
    # a tilt disc that does not fit the limits is shrunk into them
    tight = Kinematics()
    tight.q_max = tight.q_max.copy()
    tight.q_min = tight.q_min.copy()
    tight.q_max[3], tight.q_min[3] = 0.2, -0.2
    assert all(tight.within_limits(q).all() for q in recording_poses(tight, T_tool_cam, n_poses=10))


def _rig(camera_model, T_tool_cam):
    clock = SimClock()
    robot = SimRobot(clock=clock)
    robot.connect()
    T_base_board = place_board(robot.kinematics, T_tool_cam, SPEC)
    cam = SyntheticBoardCamera(robot.true_tool_pose, BoardRenderer(SPEC, camera_model), T_tool_cam, T_base_board, clock)
    return robot, cam, T_base_board


def test_record_every_pose_then_calibrate(tmp_path, camera_model, T_tool_cam):
    robot, cam, _ = _rig(camera_model, T_tool_cam)
    qs = recording_poses(robot.kinematics, T_tool_cam, n_poses=12, tilt_max_rad=0.45)
    res = record_calibration(robot, cam, tmp_path / "rec", qs, discard_frames=0)
    assert len(res.recorded) == 12 and res.skipped == 0
    recs = read_pose_records(tmp_path / "rec" / "poses.jsonl")
    assert [r.image for r in recs] == [f"{i:06d}.png" for i in range(12)]
    for r, q in zip(recs, qs, strict=True):
        assert (tmp_path / "rec" / r.image).is_file()
        assert np.abs(r.q - q).max() < 1e-4  # settled on target
        np.testing.assert_allclose(r.T_base_tool, robot.kinematics.forward(r.q), atol=1e-12)
    assert not robot.state().moving
    views, not_found = load_views(tmp_path / "rec", tmp_path / "rec" / "poses.jsonl", camera_model, SPEC)
    assert not not_found
    he = calibrate_hand_eye(views, camera_model, ("horaud",))
    d_mm, d_deg = transform_error(he.T_tool_cam, T_tool_cam)
    assert d_mm < 0.1 and d_deg < 0.1  # recorded poses are encoder readings: still within tolerance


class FailingCamera:
    """Delegates to a camera and fails at the ``fail_at``-th read."""

    def __init__(self, camera, fail_at: int) -> None:
        self.camera, self.fail_at, self.reads = camera, fail_at, 0

    def read(self):
        self.reads += 1
        if self.reads == self.fail_at:
            raise CameraError("camera 'test': no frame (disconnected?)")
        return self.camera.read()

    def close(self) -> None:
        pass


def test_failure_mid_way_keeps_views_stops_robot_and_resumes(tmp_path, camera_model, T_tool_cam):
    robot, cam, _ = _rig(camera_model, T_tool_cam)
    qs = recording_poses(robot.kinematics, T_tool_cam, n_poses=6)
    stops = []
    original_stop = robot.stop
    robot.stop = lambda: (stops.append(robot.clock.now()), original_stop())[1]
    with pytest.raises(RecordError, match=r"stopped at pose 3 of 6 .*CameraError.*3 views recorded are kept"):
        record_calibration(robot, FailingCamera(cam, 4), tmp_path / "rec", qs, discard_frames=0)
    assert stops, "the robot must be stopped on a failure"
    recs = read_pose_records(tmp_path / "rec" / "poses.jsonl")
    assert [r.image for r in recs] == ["000000.png", "000001.png", "000002.png"]
    assert sorted(p.name for p in (tmp_path / "rec").glob("*.png")) == ["000000.png", "000001.png", "000002.png"]
    # run again: resumes at pose 3, the first three are kept as they are
    before = (tmp_path / "rec" / "000000.png").read_bytes()
    res = record_calibration(robot, cam, tmp_path / "rec", qs, discard_frames=0)
    assert res.skipped == 3 and len(res.recorded) == 3
    assert len(read_pose_records(tmp_path / "rec" / "poses.jsonl")) == 6
    assert (tmp_path / "rec" / "000000.png").read_bytes() == before
    # another pose set into the same folder is refused; nothing is lost
    with pytest.raises(RecordError, match="another pose set"):
        record_calibration(robot, cam, tmp_path / "rec", qs[:4], discard_frames=0)
    assert len(read_pose_records(tmp_path / "rec" / "poses.jsonl")) == 6


def test_robot_fault_mid_way_is_reported_and_kept(tmp_path, camera_model, T_tool_cam):
    robot, cam, _ = _rig(camera_model, T_tool_cam)
    qs = recording_poses(robot.kinematics, T_tool_cam, n_poses=5)
    original_move = robot.move_to
    calls = []

    def move_then_estop(q, v_max=None):
        calls.append(1)
        original_move(q, v_max)
        if len(calls) == 2:
            robot.estop()  # an e-stop during the second move

    robot.move_to = move_then_estop
    with pytest.raises(RecordError, match=r"stopped at pose 1 of 5"):
        record_calibration(robot, cam, tmp_path / "rec", qs, discard_frames=0)
    assert len(read_pose_records(tmp_path / "rec" / "poses.jsonl")) == 1
    assert robot.state().estop


def test_pose_outside_limits_is_refused_before_moving(tmp_path, camera_model, T_tool_cam):
    robot, cam, _ = _rig(camera_model, T_tool_cam)
    with pytest.raises(RecordError, match="outside the safety layer.s soft limits on axis a"):
        record_calibration(robot, cam, tmp_path / "rec", [np.array([0, 0, 0, 0.9, 0.0])] * 3)
    assert not (tmp_path / "rec").exists()


def test_ctrl_c_stops_the_robot_and_keeps_the_views(tmp_path, camera_model, T_tool_cam):
    robot, cam, _ = _rig(camera_model, T_tool_cam)
    qs = recording_poses(robot.kinematics, T_tool_cam, n_poses=4)

    class Interrupting(FailingCamera):
        def read(self):
            self.reads += 1
            if self.reads == self.fail_at:
                raise KeyboardInterrupt
            return self.camera.read()

    stops = []
    original_stop = robot.stop
    robot.stop = lambda: (stops.append(1), original_stop())[1]
    with pytest.raises(KeyboardInterrupt):
        record_calibration(robot, Interrupting(cam, 3), tmp_path / "rec", qs, discard_frames=0)
    assert stops and len(read_pose_records(tmp_path / "rec" / "poses.jsonl")) == 2


class BlackCamera:
    """Frames of nothing (the recording does not look at them)."""

    def __init__(self) -> None:
        self.n = 0

    def read(self):
        from colibri_dock.cameras.base import Frame

        self.n += 1
        return Frame(np.zeros((36, 64, 3), np.uint8), float(self.n), self.n - 1)

    def close(self) -> None:
        pass


def test_record_over_a_pty_moves_only_through_the_safety_layer(tmp_path, T_tool_cam):
    """Against the sim-robot over a pty: a pose set with a pose outside the soft limits is refused
    before anything is sent; the poses are guarded moves at the safety layer's speed; a stall
    injected on the first move stops the recording with the drives off."""
    from colibri_dock.robot.faults import FaultConfig
    from colibri_dock.robot.serial_robot import SerialRobot
    from colibri_dock.robot.sim_server import start_sim_robot

    kin = Kinematics()
    qs = recording_poses(kin, T_tool_cam, n_poses=3, tilt_max_rad=0.2)
    with start_sim_robot("pty") as sim:
        robot = SerialRobot(sim.url)
        robot.connect()
        bad = [qs[0], np.array([0.0, 0.0, 0.0, 0.49, 0.0])]  # inside the travel (0.5 rad), not the soft limits
        with pytest.raises(RecordError, match="pose 1 is outside the safety layer's soft limits on axis a"):
            record_calibration(robot, BlackCamera(), tmp_path / "bad", bad, discard_frames=0)
        assert not any(e[2] in ("ENA", "HOME", "MOVA") for e in sim.device.executed_log())
        res = record_calibration(robot, BlackCamera(), tmp_path / "ok", qs, discard_frames=0)
        assert len(res.recorded) == 3 and res.drives == "drives: stopped and disabled"
        movas = [e[3] for e in sim.device.executed_log() if e[2] == "MOVA"]
        assert len(movas) == 3 and all(a[5] == 2_000_000 for a in movas)  # 2 mm/s guarded moves
        assert not sim.device.enabled and not sim.device.watchdog
        robot.close()
    with start_sim_robot("pty", faults=FaultConfig(stall_axis="a", stall_after_s=0.0)) as sim:
        robot = SerialRobot(sim.url)
        robot.connect()
        with pytest.raises(RecordError, match=r"stopped at pose 0 of 3 .*STALL_A.*drives: stopped and disabled"):
            record_calibration(robot, BlackCamera(), tmp_path / "stall", qs, discard_frames=0)
        assert not sim.device.enabled and not sim.device.moving()
        robot.close()
