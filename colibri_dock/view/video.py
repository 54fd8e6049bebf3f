"""``colibri-dock replay LOG --video OUT.mp4``: the run's annotated video, one frame per cycle.

The picture under the overlay is the recorded camera frame (``run --record-frames``: the
newest one at or before the cycle, from the log's frames folder, see
:mod:`colibri_dock.view.recorder`), else, for a simulation log, the scene drawn from its truth,
else a grey field. The overlay is the live view's (:mod:`colibri_dock.view.scene`) rebuilt from
the log: the perception's TEP, axis and tip of the cycle, the planner's TEP with its depth
uncertainty, the tip where the hand-eye in use (with its logged corrections) puts it, and a
header with the banner, stage, distance, speed and the last refusal. Written with
``cv2.VideoWriter`` (mp4v), no ffmpeg needed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel
from colibri_dock.logging_jsonl import LogFormatError


@dataclass
class ReplaySetup:
    camera: CameraModel
    kinematics: object
    T_tool_cam: np.ndarray                  # the calibrated hand-eye at the start
    hand_eye: list[tuple[float, np.ndarray]]  # (t, T_tool_cam) corrections from the log's events
    T_tool_cam_true: np.ndarray | None      # simulation truth (for the drawn scene)
    hub_diameter_mm: float
    lumen_diameter_mm: float


def replay_setup(run: dict) -> ReplaySetup:
    """Camera, kinematics, hand-eye and trocar of a log, from its header (the config's files)."""
    from colibri_core.config import ConfigError, config_from_dict
    from colibri_core.kinematics import Kinematics
    from colibri_core.schemas import load_robot_config, load_trocar_config
    from colibri_dock.config import DockConfig
    from colibri_dock.sim.trial import load_sim_setup

    header = run["header"]
    try:
        cfg = config_from_dict(header.get("config") or {}, DockConfig, source=f"{run['path']} header config")
    except ConfigError:
        cfg = DockConfig()  # an older log's config: the defaults' files
    calib = header.get("calibration") or {}
    if calib.get("camera"):
        camera = CameraModel.from_dict(calib["camera"])
        robot_cfg, trocar = load_robot_config(cfg.files.robot), load_trocar_config(cfg.files.trocar).trocar
        T_nominal = None
    else:
        camera, geometry, robot_cfg, T_nominal = load_sim_setup(cfg)
        trocar = geometry.trocar
    T = calib.get("T_tool_cam", T_nominal)
    if T is None:
        raise LogFormatError(f"{run['path']}: the header has no calibration.T_tool_cam")
    hand_eye = [(float(e["t"]), np.asarray(e["T_tool_cam"], float)) for e in run["events"]
                if e.get("kind") == "hand_eye" and e.get("T_tool_cam") is not None]
    true = calib.get("T_tool_cam_true")
    cam_arg = str(header.get("camera") or "")
    if true is None and (cam_arg == "sim" or cam_arg.startswith("sim:")):  # run --camera sim[:SEED[:INDEX]]
        from colibri_dock.sim.world import sample_trial

        parts = cam_arg.split(":")
        seed, index = (int(p) if p.isdigit() else 0 for p in (parts + ["0", "0"])[1:3])
        geometry = load_sim_setup(cfg)[1]
        true = sample_trial(cfg.sim, Kinematics(robot_cfg), camera, geometry, np.asarray(T, float),
                            seed=seed, index=index).T_tool_cam_true
    return ReplaySetup(camera, Kinematics(robot_cfg), np.asarray(T, float), hand_eye,
                       None if true is None else np.asarray(true, float), float(trocar.hub_diameter_mm),
                       float(trocar.lumen_diameter_mm))


def read_frames_index(folder: Path) -> tuple[np.ndarray, list[Path]]:
    """Times and files of a frames folder (``index.jsonl``); bad lines are skipped."""
    times, files = [], []
    index = folder / "index.jsonl"
    if not index.is_file():
        return np.zeros(0), []
    for line in index.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            rec = json.loads(line)
            t, name = float(rec["t"]), str(rec["file"])
        except (ValueError, KeyError, TypeError):
            continue
        if (folder / name).is_file():
            times.append(t)
            files.append(folder / name)
    order = np.argsort(times, kind="stable")
    return np.asarray(times, float)[order], [files[i] for i in order]


def _banner(c: dict, refused: bool) -> str:
    r = c.get("robot") or {}
    if r.get("fault") or r.get("estop") or r.get("watchdog") or refused:
        return "FAULT"
    return "ENABLED" if r.get("enabled") and c.get("enabled", True) else "DISABLED"


def _header(c: dict, distance: float, speed: float, refusal: dict | None) -> list[str]:
    tel, est = c.get("plan") or {}, c.get("estimate") or {}

    def f(v, fmt):
        return "-" if v is None or not np.isfinite(v) else fmt.format(v)

    lines = [f"t {c['t']:6.2f} s   {str(c.get('stage', '')).upper()}" + ("   PAUSED" if c.get("paused") else ""),
             f"to TEP {f(distance, '{:.2f}')} mm   speed {f(speed, '{:.2f}')} mm/s",
             f"axis {f(np.degrees(tel.get('axis_err_rad', np.nan)), '{:.2f}')} deg   "
             f"off ray {f(tel.get('lateral_mm', np.nan), '{:.3f}')} mm   conf {f(est.get('confidence'), '{:.2f}')}"]
    if refusal is not None:
        lines.append(f"REFUSED t {refusal['t']:.2f} s: {refusal.get('check', '')}")
    return lines


def _picture(setup: ReplaySetup, c: dict, cam: CameraModel, T_true: np.ndarray | None, frame_file: Path | None):
    import cv2

    from colibri_core.overlay import axis_pose
    from colibri_dock.view.scene import schematic_frame
    from colibri_dock.view.scene import world_pose as pose

    if frame_file is not None:
        bgr = cv2.imread(str(frame_file), cv2.IMREAD_COLOR)
        if bgr is not None:
            return cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (cam.width, cam.height),
                              interpolation=cv2.INTER_AREA)
    truth = c.get("truth")
    if truth and T_true is not None and c.get("q") is not None:
        T_bt = axis_pose(np.asarray(truth["tep_base"], float), np.asarray(truth["axis_base"], float))
        T_cam_trocar, T_cam_tool = pose(setup.kinematics, c["q"], T_bt, T_true)
        return schematic_frame(cam, T_cam_trocar, T_cam_tool, setup.hub_diameter_mm, setup.lumen_diameter_mm)
    return np.full((cam.height, cam.width, 3), 40, np.uint8)


def _geometry(setup: ReplaySetup, c: dict, T_tc: np.ndarray) -> dict:
    from colibri_dock.perception.geometry import calibrated_tip_px
    from colibri_dock.view.scene import overlay_geometry

    est = c.get("estimate") or None
    if c.get("q") is None:
        return overlay_geometry(setup.camera, None, est)
    T_base_cam = setup.kinematics.forward(np.asarray(c["q"], float)) @ T_tc
    tel = c.get("plan") or {}
    std = tel.get("depth_std_mm")
    cov = None if std is None else np.eye(3) * float(std) ** 2
    axis = None
    if est and est.get("axis_cam") is not None:
        axis = T_base_cam[:3, :3] @ np.asarray(est["axis_cam"], float)
    return overlay_geometry(setup.camera, T_base_cam, est, tel.get("tep_base"), cov, axis,
                            calibrated_tip_px(setup.camera, T_tc))


def write_video(run: dict, out: str | Path, frames_dir: str | Path | None = None, width: int = 960,
                speeds: np.ndarray | None = None) -> dict:
    """Write the annotated video (one frame per cycle, at the log's cycle rate); returns what
    was written (``frames``, ``size``, ``fps``, ``picture``: recorded | drawn | none)."""
    import cv2

    from colibri_dock.view.recorder import frames_dir_for
    from colibri_dock.view.scene import annotate

    setup = replay_setup(run)
    folder = Path(frames_dir) if frames_dir is not None else frames_dir_for(run["path"])
    f_times, f_files = read_frames_index(folder)
    w = min(int(width), setup.camera.width)
    h = int(round(setup.camera.height * w / setup.camera.width)) // 2 * 2
    w = w // 2 * 2
    cam = setup.camera.scaled(w, h)
    t = run["t"]
    fps = float(1.0 / np.median(np.diff(t))) if len(t) > 1 and np.median(np.diff(t)) > 0 else 30.0
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"{out}: cannot write an mp4v video here (OpenCV VideoWriter refused)")
    violations = sorted((float(e["t"]), e) for e in run["events"] if e.get("kind") == "violation")
    dist = np.linalg.norm(run["tep_base"] - run["tip"], axis=1)
    speeds = np.full(len(t), np.nan) if speeds is None else speeds
    try:
        for i, c in enumerate(run["cycles"]):
            T_tc = setup.T_tool_cam
            for te, T in setup.hand_eye:
                if te <= c["t"]:
                    T_tc = T
            k = int(np.searchsorted(f_times, c["t"] + 1e-9)) - 1
            img = _picture(setup, c, cam, setup.T_tool_cam_true, f_files[k] if k >= 0 else None)
            past = [e for te, e in violations if te <= c["t"]]
            refusal = past[-1] if past else None
            img = annotate(img, _geometry(setup, c, T_tc), _header(c, dist[i], speeds[i], refusal),
                           _banner(c, refusal is not None))
            writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    picture = "recorded" if f_files else ("drawn" if setup.T_tool_cam_true is not None else "none")
    return {"frames": len(run["cycles"]), "size": (w, h), "fps": fps, "picture": picture, "path": out}
