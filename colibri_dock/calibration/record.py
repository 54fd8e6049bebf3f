"""Record a calibration set with the robot: move through a pose set, wait until settled, grab
an image and the measured pose at each, write ``NNNNNN.png`` + ``poses.jsonl``.

Every motion (homing, each pose) goes through the safety layer (:class:`~colibri_dock.safety.
SafetyLayer`: soft limits, speed caps, guarded moves that watch for faults and the arrival);
the pose set is checked against its soft limits before anything moves. Every view is on disk
(image first, then its pose line) before the next move, so a failure mid-way keeps everything
recorded so far; every exit (done, failure, Ctrl-C) stops the robot and disables the drives.
Running the same command again on the folder resumes with the first pose not yet recorded.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colibri_core.kinematics import Kinematics
from colibri_core.transforms import compose
from colibri_dock.calibration.poses import PoseRecord, append_pose_record, pose_set, read_pose_records
from colibri_dock.safety import SafetyConfig, SafetyLayer

RECORD_META = "record.json"
RECORD_FORMAT = "colibridoc-calibration-recording"


class RecordError(RuntimeError):
    """A recording stopped (robot, camera or folder problem); the views so far are kept."""


@dataclass
class RecordResult:
    folder: Path
    recorded: list[PoseRecord]  # this run's views
    skipped: int  # views already in the folder (resume)
    total: int
    drives: str = ""  # how the drives were left (drives_off)


def default_target(kinematics: Kinematics, T_tool_cam: np.ndarray, distance_mm: float = 55.0,
                   q_start: np.ndarray | None = None) -> np.ndarray:
    """Where the board is expected (base frame): ``distance_mm`` along the optical axis of the
    camera at ``q_start`` (home by default) with the nominal ``T_tool_cam``. Place the board
    there, facing the camera, before recording."""
    q0 = np.asarray(kinematics.config.home_position if q_start is None else q_start, dtype=float)
    T_base_cam = compose(kinematics.forward(q0), T_tool_cam)
    return T_base_cam[:3, 3] + distance_mm * T_base_cam[:3, 2]


def recording_poses(kinematics: Kinematics, T_tool_cam: np.ndarray, n_poses: int = 25,
                    tilt_max_rad: float = 0.45, distance_mm: float = 55.0, aim_spread_mm: float = 3.0,
                    z_range_mm: tuple[float, float] = (-4.0, 4.0), seed: int = 0) -> list[np.ndarray]:
    """The default pose set of ``calibrate record`` (pure): :func:`pose_set` aimed at
    :func:`default_target`."""
    target = default_target(kinematics, T_tool_cam, distance_mm)
    return pose_set(kinematics, T_tool_cam, target, n_poses=n_poses, tilt_max_rad=tilt_max_rad,
                    z_range_mm=z_range_mm, aim_spread_mm=aim_spread_mm, seed=seed)


def _prepare_folder(folder: Path, qs: list[np.ndarray], meta: dict) -> int:
    """Create the folder or check it holds a recording of the same pose set; returns how many
    views are already recorded (resume)."""
    folder.mkdir(parents=True, exist_ok=True)
    meta_path = folder / RECORD_META
    poses_path = folder / "poses.jsonl"
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        old_qs = np.array(old.get("poses", []), dtype=float).reshape(-1, 5)
        new_qs = np.array(qs, dtype=float).reshape(-1, 5)
        if old.get("format") != RECORD_FORMAT or old_qs.shape != new_qs.shape or not np.allclose(old_qs, new_qs,
                                                                                                  atol=1e-9):
            raise RecordError(f"{folder}: holds a recording of another pose set (use a new folder, or the "
                              "same --poses-count/--tilt-max-deg/--distance-mm/--seed to resume)")
        if not poses_path.is_file():
            return 0
        done = read_pose_records(poses_path)
        for r in done:  # a view counts only with its image
            if not (folder / r.image).is_file():
                raise RecordError(f"{folder}: poses.jsonl lists {r.image} but the image is missing")
        return len(done)
    if any(folder.iterdir()):
        raise RecordError(f"{folder}: folder is not empty and holds no calibration recording (use a new folder)")
    from colibri_core.dataset import atomic_write_json

    atomic_write_json(meta_path, {**meta, "format": RECORD_FORMAT, "poses": [list(map(float, q)) for q in qs],
                                  "created": time.strftime("%Y-%m-%dT%H:%M:%S")})
    return 0


def record_calibration(robot, camera, folder: str | Path, qs: list[np.ndarray], meta: dict | None = None,
                       move_timeout_s: float = 60.0, settle_s: float | None = None, bring_up: bool = True,
                       discard_frames: int = 1, progress: Callable[[int, int, PoseRecord], None] | None = None,
                       safety: SafetyConfig | None = None) -> RecordResult:
    """Record one view per joint vector of ``qs`` (resuming a partial recording).

    ``robot``: a connected :class:`~colibri_dock.robot.base.Robot`; ``camera``: anything with
    ``read() -> Frame`` (``colibri_dock.cameras``); ``safety``: the limits every motion is checked
    against (default :class:`SafetyConfig`'s). With ``bring_up`` the drives are enabled and the
    robot homed if it is not. ``discard_frames`` frames are dropped after settling (a live camera
    may hold a frame exposed during the move). Each exit stops the robot and disables the
    drives; a failure raises :class:`RecordError` saying how many views are kept."""
    from colibri_core.dataset import write_png
    from colibri_dock.robot.session import drives_off

    folder = Path(folder)
    kin: Kinematics = robot.kinematics
    layer = SafetyLayer(robot, safety or SafetyConfig(), getattr(robot, "clock", None))
    for i, q in enumerate(qs):
        q = np.asarray(q, dtype=float).reshape(5)
        bad = ~np.isfinite(q) | (q < layer.q_lo) | (q > layer.q_hi)
        if bad.any():
            ax = int(np.argmax(bad))
            raise RecordError(f"pose {i} is outside the safety layer's soft limits on axis {'xyzab'[ax]} "
                              f"({q[ax]:.4g} not in [{layer.q_lo[ax]:.4g}, {layer.q_hi[ax]:.4g}])")
    skipped = _prepare_folder(folder, qs, meta or {})
    poses_path = folder / "poses.jsonl"
    recorded: list[PoseRecord] = []
    try:
        if skipped < len(qs) and bring_up:
            layer.enable(True)
            if not layer.state().homed:
                layer.home()
        for i in range(skipped, len(qs)):
            q_target = np.asarray(qs[i], dtype=float)
            layer.guarded_move(q_target, timeout_s=move_timeout_s)
            layer.clock.sleep(kin.config.settling_time_s if settle_s is None else settle_s)
            for _ in range(discard_frames):
                camera.read()
            frame = camera.read()
            q = np.asarray(robot.pose(), dtype=float)  # measured after the grab
            name = f"{i:06d}.png"
            write_png(folder / name, np.ascontiguousarray(frame.rgb, dtype=np.uint8))
            rec = PoseRecord(name, q, kin.forward(q), i,
                             {"q_target": q_target.tolist(), "timestamp": float(frame.timestamp)})
            append_pose_record(poses_path, rec)
            recorded.append(rec)
            if progress:
                progress(i, len(qs), rec)
    except BaseException as exc:  # any failure (Ctrl-C included) stops the robot and keeps the views
        off = drives_off(robot)
        if not isinstance(exc, Exception):
            raise
        n = skipped + len(recorded)
        raise RecordError(f"recording stopped at pose {n} of {len(qs)} ({type(exc).__name__}: {exc}); "
                          f"the {n} views recorded are kept in {folder} (run again to resume); {off}") from exc
    return RecordResult(folder, recorded, skipped, len(qs), str(drives_off(robot)))


def open_robot(url: str, config=None, clock=None):
    """A robot from ``--port``: ``sim`` (in-process simulated robot) or a serial/TCP URL for
    ``colibri_dock.robot.serial_robot.SerialRobot``. The robot is connected."""
    if url in ("sim", "sim://", "sim:"):
        from colibri_dock.robot.sim_robot import SimRobot

        robot = SimRobot(config=config, clock=clock)
    else:
        try:
            from colibri_dock.robot.serial_robot import SerialRobot
        except ImportError as exc:
            raise RecordError(f"--port {url}: the serial robot driver is not available ({exc})") from None
        robot = SerialRobot(url, config=config)
    robot.connect()
    return robot


class CaptureCamera:
    """Frames through ``cv2.VideoCapture`` (fallback when ``colibri_dock.cameras`` is absent)."""

    def __init__(self, source: int | str, width: int = 1280, height: int = 720) -> None:
        import cv2

        self._cap = cv2.VideoCapture(source)
        if not self._cap.isOpened():
            raise RecordError(f"camera {source!r}: cannot open")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self.source, self._index = source, 0

    def read(self):
        import cv2

        from colibri_dock.cameras.base import Frame

        for _ in range(3):  # drop buffered frames: the image must be taken after the robot settled
            self._cap.grab()
        ok, bgr = self._cap.read()
        if not ok:
            raise RecordError(f"camera {self.source!r}: no frame")
        self._index += 1
        return Frame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), time.monotonic(), self._index - 1)

    def close(self) -> None:
        self._cap.release()


def open_record_camera(spec: str, width: int = 1280, height: int = 720):
    """A camera from ``--camera`` via ``colibri_dock.cameras.open_camera`` (device index, URL,
    replay folder)."""
    try:
        from colibri_dock.cameras import open_camera
    except ImportError:
        return CaptureCamera(int(spec) if spec.isdigit() else spec, width, height)
    return open_camera(spec, width=width, height=height)
