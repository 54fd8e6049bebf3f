"""``colibri-dock calibrate``: camera intrinsics (ChArUco), eye-in-hand hand-eye, recording a
calibration set with the robot, and synthetic calibration sets with known truth.

Every command imports its backend lazily; bad input ends with one ``error:`` line (exit 2), a
robot / camera failure while recording with one line and exit 1, Ctrl-C with exit 130.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path

import typer

from colibri_core.cli_errors import exc_line, interrupted, runtime_failure, usage_error

BOARD_HELP = "ChArUco board: charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT (e.g. charuco:11x7:2.5:1.8:DICT_4X4_50)"
DEFAULT_BOARD = "charuco:11x7:2.5:1.8:DICT_4X4_50"

calibrate_app = typer.Typer(no_args_is_help=True, add_completion=False,
                            help="Calibrate the camera (intrinsics) and the hand-eye transform T_tool_cam.")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the colibri-dock app."""
    app.add_typer(calibrate_app, name="calibrate")


def _run(fn: Callable[[], None]) -> None:
    """Run a command body; known input errors become one ``error:`` line and exit code 2, a
    robot / camera / recording failure one line and exit code 1."""
    from colibri_core.camera import CalibrationFileError
    from colibri_core.config import ConfigError
    from colibri_dock.calibration.board import BoardSpecError
    from colibri_dock.calibration.intrinsics import CalibrationError
    from colibri_dock.calibration.poses import PoseFileError
    from colibri_dock.calibration.record import RecordError
    from colibri_dock.calibration.synthetic import SyntheticSetError
    from colibri_dock.cameras.base import CameraError
    from colibri_dock.robot.base import RobotError

    try:
        fn()
    except (BoardSpecError, CalibrationError, CalibrationFileError, ConfigError, PoseFileError,
            SyntheticSetError, FileNotFoundError) as exc:
        usage_error(exc_line(exc))
    except ValueError as exc:  # e.g. load_transform_yaml on a bad file, pose limits
        usage_error(exc_line(exc))
    except RecordError as exc:
        if exc.__cause__ is not None:  # "recording stopped at pose N": a failure while recording
            runtime_failure(exc_line(exc))
        usage_error(exc_line(exc))  # refused before the robot moved: the --out folder, the pose set
    except (CameraError, RobotError) as exc:  # the robot / camera failed (connecting, recording)
        runtime_failure(exc_line(exc))


def _board(spec: str):
    from colibri_dock.calibration.board import BoardSpec

    return BoardSpec.parse(spec)


def _load_T(path: Path, name: str = "T_tool_cam"):
    from colibri_core.transforms import load_transform_yaml

    return load_transform_yaml(path, name)


# ----------------------------------------------------------------------------- camera
@calibrate_app.command("camera")
def camera_cmd(
    images: Path = typer.Option(..., "--images", help="Folder of board images (png/jpg)."),
    board: str = typer.Option(DEFAULT_BOARD, "--board", help=BOARD_HELP),
    out: Path = typer.Option(Path("camera.yaml"), "--out", help="Output camera file (OpenCV FileStorage YAML)."),
    min_corners: int = typer.Option(8, "--min-corners", min=4, help="Corners an image needs to be used."),
    min_images: int = typer.Option(4, "--min-images", min=3, help="Usable images needed."),
    free_k3: bool = typer.Option(False, "--free-k3", help="Also estimate k3 (default: k3 = 0, narrow-field lens)."),
    tangential: str = typer.Option("auto", "--tangential", help="p1, p2: auto (kept only when significant, "
                                   ">= 3 sigma) | estimate | zero."),
) -> None:
    """Camera intrinsics from ChArUco board images (OpenCV FileStorage camera.yaml).

    ChArUco detection, cv2.calibrateCamera, a second pass with the first intrinsics; writes
    camera_matrix, distortion_coefficients, image size, RMS and per-image errors (+ OUT.report.json).
    """

    def body() -> None:
        from colibri_core.camera import CameraModel
        from colibri_core.dataset import atomic_write_json
        from colibri_dock.calibration.intrinsics import calibrate_folder

        spec = _board(board)
        if tangential not in ("auto", "estimate", "zero"):
            usage_error(f"--tangential {tangential!r}: expected auto, estimate or zero")
        from colibri_core.paths import check_output_file

        check_output_file(out, "--out")
        res = calibrate_folder(images, spec, min_corners=min_corners, min_images=min_images, fix_k3=not free_k3,
                               tangential=tangential)
        cam = res.camera
        cam.to_yaml(out, extra=res.summary_extra(str(spec)))
        CameraModel.from_yaml(out)  # the written file must load back through the shared model
        atomic_write_json(out.with_name(out.name + ".report.json"), {
            "board": str(spec), "rms_px": res.rms_px, "passes": res.passes, "tangential": res.tangential,
            "tangential_z": res.tangential_z,
            "K": cam.K.tolist(), "dist": cam.dist.tolist(), "width": cam.width, "height": cam.height,
            "std_fx_fy_cx_cy_px": None if res.std_K is None else res.std_K.tolist(),
            "images": [{"image": r.name, "corners": r.n_corners, "error_px": r.error_px} for r in res.images],
            "not_found": res.not_found})
        typer.echo(f"{'image':<28} {'corners':>7} {'error_px':>9}")
        for r in res.images:
            err = "not used" if r.error_px is None else f"{r.error_px:9.3f}"
            typer.echo(f"{r.name:<28} {r.n_corners:>7} {err:>9}")
        if res.not_found:
            typer.echo(f"board not found (or < {min_corners} corners) in {len(res.not_found)} image(s): "
                       + ", ".join(res.not_found))
        std = res.std_K if res.std_K is not None else [float("nan")] * 4
        typer.echo(f"fx {cam.fx:.2f} fy {cam.fy:.2f} px (+-{std[0]:.2f}, {std[1]:.2f}); cx {cam.cx:.2f} "
                   f"cy {cam.cy:.2f} px (+-{std[2]:.2f}, {std[3]:.2f}); dist {' '.join(f'{d:.5g}' for d in cam.dist)}")
        if res.tangential_z is not None:
            kept = "kept" if res.tangential else "not significant, held at 0"
            typer.echo(f"tangential p1, p2: {kept} (max |p| / std = {res.tangential_z:.1f}; --tangential)")
        typer.echo(f"RMS reprojection error {res.rms_px:.4f} px over {len(res.used)} images; wrote {out}")

    _run(body)


# ----------------------------------------------------------------------------- hand-eye
@calibrate_app.command("hand-eye")
def hand_eye_cmd(
    images: Path = typer.Option(..., "--images", help="Folder of board images taken by the robot camera."),
    poses: Path = typer.Option(None, "--poses", help="poses.jsonl (default: IMAGES/poses.jsonl)."),
    camera: Path = typer.Option(..., "--camera", help="Camera file (from calibrate camera)."),
    board: str = typer.Option(DEFAULT_BOARD, "--board", help=BOARD_HELP),
    method: str = typer.Option("horaud", "--method", help="tsai|park|horaud|andreff|daniilidis|all"),
    out: Path = typer.Option(Path("hand_eye.yaml"), "--out", help="Output T_tool_cam (OpenCV FileStorage YAML)."),
    holdout_every: int = typer.Option(5, "--holdout-every", min=0,
                                      help="Hold out every N-th view for residuals (0: none)."),
    robot_config: Path = typer.Option(None, "--robot-config", help="Robot config (for poses given as q only)."),
    robust: bool = typer.Option(False, "--robust", help="Soft-L1 loss (1 px) in the refinement."),
) -> None:
    """Eye-in-hand hand-eye calibration: T_tool_cam from robot poses and board images.

    Board poses from the images, robot poses from POSES, cv2.calibrateHandEye (one or all
    methods), reprojection refinement, residuals on held-out views.
    """

    def body() -> None:
        import numpy as np

        from colibri_core.camera import CameraModel
        from colibri_core.dataset import atomic_write_json
        from colibri_core.kinematics import Kinematics
        from colibri_core.schemas import load_robot_config
        from colibri_core.transforms import load_transform_yaml, save_transform_yaml
        from colibri_dock.calibration.hand_eye import METHODS, calibrate_hand_eye, load_views, transform_error
        from colibri_dock.calibration.intrinsics import CalibrationError

        methods = list(METHODS) if method == "all" else [method]
        if method != "all" and method not in METHODS:
            raise CalibrationError(f"--method {method!r}: expected one of {', '.join(METHODS)}, all")
        spec = _board(board)
        from colibri_core.paths import check_output_file

        check_output_file(out, "--out")
        cam = CameraModel.from_yaml(camera)
        kin = Kinematics(load_robot_config(robot_config)) if robot_config else None
        poses_path = poses if poses is not None else images / "poses.jsonl"
        views, not_found = load_views(images, poses_path, cam, spec, kinematics=kin)
        if not_found:
            typer.echo(f"board not found in {len(not_found)} image(s): {', '.join(not_found)}")
        res = calibrate_hand_eye(views, cam, methods, holdout_every=holdout_every,
                                 refine_loss="soft_l1" if robust else "linear")
        typer.echo(res.diversity.message)
        typer.echo(f"{'method':<12} {'fit_px':>8} {'held_mm':>8} {'held_deg':>8} {'held_px':>8} "
                   f"{'vs_refined_mm':>13} {'vs_refined_deg':>14}")
        for m in res.methods:
            d_mm, d_deg = transform_error(m.T_tool_cam, res.T_tool_cam)
            h = m.holdout
            typer.echo(f"{m.method:<12} {m.train_reprojection_px:8.3f} {h.get('translation_rms_mm', np.nan):8.4f} "
                       f"{h.get('rotation_rms_deg', np.nan):8.4f} {h.get('reprojection_rms_px', np.nan):8.3f} "
                       f"{d_mm:13.4f} {d_deg:14.4f}")
        hs = res.holdout.summary() if res.holdout is not None else {"n": 0}
        if hs["n"]:
            typer.echo(f"{'refined':<12} {res.rms_px:8.3f} {hs['translation_rms_mm']:8.4f} "
                       f"{hs['rotation_rms_deg']:8.4f} {hs['reprojection_rms_px']:8.3f}")
            typer.echo(f"held-out residuals over {hs['n']} views: translation RMS {hs['translation_rms_mm']:.4f} mm "
                       f"(max {hs['translation_max_mm']:.4f}), rotation RMS {hs['rotation_rms_deg']:.4f} deg "
                       f"(max {hs['rotation_max_deg']:.4f}), reprojection RMS {hs['reprojection_rms_px']:.3f} px")
        else:
            typer.echo(f"refined from {res.method}: RMS {res.rms_px:.3f} px (no held-out views)")
        save_transform_yaml(out, res.T_tool_cam, "T_tool_cam", extra=res.extra())
        load_transform_yaml(out, "T_tool_cam")  # must load back as the runtime loads it
        atomic_write_json(out.with_name(out.name + ".report.json"), {
            "T_tool_cam": res.T_tool_cam.tolist(), "T_base_board": res.T_base_board.tolist(),
            "start_method": res.method, "refine_rms_px": res.rms_px, "not_found": not_found,
            "diversity": {"message": res.diversity.message, "axis_spread_deg": res.diversity.axis_spread_deg,
                          "max_rotation_deg": res.diversity.max_rotation_deg},
            "methods": [{"method": m.method, "T_tool_cam": m.T_tool_cam.tolist(),
                         "fit_reprojection_px": m.train_reprojection_px, "holdout": m.holdout} for m in res.methods],
            "holdout": hs, "holdout_views": [
                {"image": n, "translation_mm": t, "rotation_deg": r, "reprojection_px": p}
                for n, t, r, p in zip(res.holdout.names, res.holdout.translation_mm.tolist(),
                                      res.holdout.rotation_deg.tolist(), res.holdout.reprojection_px.tolist(),
                                      strict=True)]})
        t = res.T_tool_cam[:3, 3]
        typer.echo(f"T_tool_cam t = [{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] mm; wrote {out}")

    _run(body)


# ----------------------------------------------------------------------------- record
def _record_camera(camera: str, robot, kin, T_tool_cam, board: str, width: int, height: int, distance_mm: float,
                   clock):
    """``(camera, truth writer or None)`` of ``calibrate record``: the rig's camera, or (``synthetic``)
    the board rendered from the simulated robot's true pose, whose truth is written beside the views."""
    if camera != "synthetic":
        from colibri_dock.calibration.record import RecordError, open_record_camera

        try:
            return open_record_camera(camera, width, height), None
        except RecordError as exc:  # the camera cannot be opened
            runtime_failure(exc_line(exc))
    from colibri_core.camera import CameraModel
    from colibri_core.config import default_config_path
    from colibri_dock.calibration.synthetic import BoardRenderer, SyntheticBoardCamera, place_board, write_truth

    spec = _board(board)
    cam_model = CameraModel.from_yaml(default_config_path("camera.yaml")).scaled(width, height)
    T_base_board = place_board(kin, T_tool_cam, spec, distance_mm)
    cam = SyntheticBoardCamera(robot.true_tool_pose, BoardRenderer(spec, cam_model, None, distance_mm),
                               T_tool_cam, T_base_board, clock)
    return cam, lambda out: write_truth(out, cam_model, T_tool_cam, T_base_board,
                                        {"board": str(spec), "source": "record"})


@calibrate_app.command("record")
def record_cmd(
    port: str = typer.Option(..., "--port", help="Robot: 'sim' (in-process simulated robot) or a serial/TCP URL."),
    camera: str = typer.Option(..., "--camera",
                               help="Camera: device index, URL, replay folder, or 'synthetic' (renders the "
                                    "board from the simulated robot's pose; needs --port sim)."),
    out: Path = typer.Option(..., "--out", help="Output folder (images + poses.jsonl); resumed if re-run."),
    poses_count: int = typer.Option(25, "--poses-count", min=3, help="Number of poses."),
    tilt_max_deg: float = typer.Option(25.0, "--tilt-max-deg", min=1.0, help="Largest tilt (A and B)."),
    distance_mm: float = typer.Option(55.0, "--distance-mm", min=10.0,
                                      help="Board distance along the optical axis at home."),
    z_range_mm: float = typer.Option(4.0, "--z-range-mm", min=0.0, help="Insertion spread +- (mm)."),
    hand_eye: Path = typer.Option(None, "--hand-eye", help="Nominal T_tool_cam to aim the camera "
                                                           "(default configs/hand_eye.yaml)."),
    robot_config: Path = typer.Option(None, "--robot-config", help="Robot config (default configs/robot.yaml)."),
    board: str = typer.Option(DEFAULT_BOARD, "--board", help=BOARD_HELP + " (synthetic camera)"),
    width: int = typer.Option(1280, "--width", min=16, help="Requested camera width."),
    height: int = typer.Option(720, "--height", min=16, help="Requested camera height."),
    seed: int = typer.Option(0, "--seed", help="Seed of the pose set's aim offsets."),
) -> None:
    """Record a calibration set: robot poses spanning both tilt axes, one image at each.

    Writes NNNNNN.png + poses.jsonl (measured poses); resumes a partial recording. Place the
    board --distance-mm ahead of the camera at home, facing it.
    """

    def body() -> None:
        import numpy as np

        from colibri_core.config import default_config_path
        from colibri_core.kinematics import Kinematics
        from colibri_core.schemas import load_robot_config
        from colibri_dock.calibration.record import RecordError, open_robot, record_calibration, recording_poses

        cfg = load_robot_config(robot_config)
        kin = Kinematics(cfg)
        T_tool_cam = _load_T(hand_eye or default_config_path("hand_eye.yaml"))
        qs = recording_poses(kin, T_tool_cam, n_poses=poses_count, tilt_max_rad=np.deg2rad(tilt_max_deg),
                             distance_mm=distance_mm, z_range_mm=(-z_range_mm, z_range_mm), seed=seed)
        synthetic = camera == "synthetic"
        if synthetic and port != "sim":
            usage_error("--camera synthetic renders from the simulated robot: use it with --port sim")
        clock = None
        if port == "sim":
            from colibri_dock.clock import SimClock

            clock = SimClock()
        try:
            robot = open_robot(port, config=cfg, clock=clock)
        except RecordError as exc:  # the serial driver is not available here
            runtime_failure(exc_line(exc))
        try:
            cam, truth = _record_camera(camera, robot, kin, T_tool_cam, board, width, height, distance_mm, clock)
            meta = {"port": port, "camera": camera, "distance_mm": distance_mm, "board": board}

            def progress(i: int, n: int, rec) -> None:
                q = rec.q
                typer.echo(f"[{i + 1}/{n}] {rec.image}  x {q[0]:+.3f} y {q[1]:+.3f} z {q[2]:+.3f} mm  "
                           f"a {np.rad2deg(q[3]):+.2f} b {np.rad2deg(q[4]):+.2f} deg")

            try:
                res = record_calibration(robot, cam, out, qs, meta=meta, discard_frames=0 if synthetic else 1,
                                         progress=progress)
                if truth is not None:
                    truth(out)
            except KeyboardInterrupt:  # the robot was stopped, its drives are off
                interrupted(f"interrupted (Ctrl-C): the views recorded so far are kept in {out} (run again to resume)")
            finally:
                cam.close()
        finally:
            with contextlib.suppress(Exception):
                robot.close()
        if res.skipped:
            typer.echo(f"resumed: {res.skipped} views were already recorded")
        typer.echo(f"recorded {len(res.recorded)} views ({res.total} in the set) in {out}")

    _run(body)


# ----------------------------------------------------------------------------- synth
@calibrate_app.command("synth")
def synth_cmd(
    out: Path = typer.Option(..., "--out", help="Output folder (empty, or a previous synthetic set)."),
    board: str = typer.Option(DEFAULT_BOARD, "--board", help=BOARD_HELP),
    camera: Path = typer.Option(None, "--camera", help="Truth camera (default configs/camera.yaml)."),
    hand_eye: Path = typer.Option(None, "--hand-eye", help="Truth T_tool_cam (default configs/hand_eye.yaml)."),
    width: int = typer.Option(None, "--width", help="Render at this width (camera rescaled; default its own)."),
    height: int = typer.Option(None, "--height", help="Render at this height."),
    poses_count: int = typer.Option(25, "--poses-count", min=3, help="Number of robot poses."),
    tilt_max_deg: float = typer.Option(25.0, "--tilt-max-deg", min=0.5, help="Largest tilt (A and B)."),
    distance_mm: float = typer.Option(55.0, "--distance-mm", min=10.0, help="Board distance at home (mm)."),
    noise: float = typer.Option(0.0, "--noise", min=0.0, help="Gaussian pixel noise sigma (grey levels)."),
    blur: float = typer.Option(0.0, "--blur", min=0.0, help="Gaussian blur sigma (px)."),
    perturb_mm: float = typer.Option(0.0, "--perturb-mm", min=0.0,
                                     help="Perturb the truth T_tool_cam by this translation (random direction)."),
    perturb_deg: float = typer.Option(0.0, "--perturb-deg", min=0.0, help="... and this rotation."),
    one_axis: bool = typer.Option(False, "--one-axis", help="Degenerate pose set: tilt about A only."),
    seed: int = typer.Option(0, "--seed"),
    robot_config: Path = typer.Option(None, "--robot-config", help="Robot config (default configs/robot.yaml)."),
) -> None:
    """Generate a synthetic calibration set with known truth (images, poses, truth/).

    Board images drawn from simulated robot poses + poses.jsonl + truth/ (camera.yaml,
    hand_eye.yaml, board.yaml, synth.json).
    """

    def body() -> None:
        import numpy as np

        from colibri_core.camera import CameraModel
        from colibri_core.config import default_config_path
        from colibri_core.kinematics import Kinematics
        from colibri_core.schemas import load_robot_config
        from colibri_dock.calibration.synthetic import RenderOptions, make_synthetic_set, perturb_T, place_board

        spec = _board(board)
        cam = CameraModel.from_yaml(camera or default_config_path("camera.yaml"))
        if width or height:
            w = width or round(cam.width * height / cam.height)
            h = height or round(cam.height * width / cam.width)
            cam = cam.scaled(w, h)
        T_tool_cam = _load_T(hand_eye or default_config_path("hand_eye.yaml"))
        rng = np.random.default_rng(seed)
        T_tool_cam = perturb_T(T_tool_cam, perturb_mm, np.deg2rad(perturb_deg), rng)
        kin = Kinematics(load_robot_config(robot_config))
        qs = None
        if one_axis:
            from colibri_core.transforms import compose, make_T
            from colibri_dock.calibration.poses import aim_joints

            T_bb = place_board(kin, T_tool_cam, spec, distance_mm)
            target = compose(T_bb, make_T(t=spec.centre_mm))[:3, 3]
            qs = [aim_joints(kin, T_tool_cam, target, a, 0.0, 0.0)
                  for a in np.linspace(-1, 1, poses_count) * np.deg2rad(tilt_max_deg)]
        s = make_synthetic_set(out, cam, T_tool_cam, spec, n_poses=poses_count, seed=seed,
                               options=RenderOptions(noise_sigma=noise, blur_sigma_px=blur), kinematics=kin,
                               distance_mm=distance_mm, tilt_max_rad=np.deg2rad(tilt_max_deg), qs=qs)
        typer.echo(f"wrote {len(s.records)} images {cam.width}x{cam.height} + poses.jsonl + truth/ to {out}")
        typer.echo(f"calibrate with: colibri-dock calibrate camera --images {out} --board {spec}; "
                   f"colibri-dock calibrate hand-eye --images {out} --camera camera.yaml --board {spec}")

    _run(body)
