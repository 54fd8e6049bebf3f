"""Calibration accuracy against synthetic truth, and timings.

Prints markdown tables: (1) intrinsics errors, (2) hand-eye errors of every closed-form
method and of the refinement, from detected corners and from exact board poses, (3) hand-eye
error vs Gaussian pixel noise, (4) timings (render, detection + calibration).

    .venv/bin/python benchmarks/calib_accuracy.py [--width 1280 --height 720] [--poses 25]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.transforms import load_transform_yaml
from colibri_dock.calibration.board import BoardSpec
from colibri_dock.calibration.hand_eye import METHODS, View, calibrate_hand_eye, load_views, transform_error
from colibri_dock.calibration.intrinsics import calibrate_folder
from colibri_dock.calibration.synthetic import RenderOptions, make_synthetic_set, perturb_T


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--poses", type=int, default=25)
    ap.add_argument("--board", default="charuco:11x7:2.5:1.8:DICT_4X4_50")
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()

    spec = BoardSpec.parse(args.board)
    truth_cam = CameraModel.from_yaml(default_config_path("camera.yaml")).scaled(args.width, args.height)
    nominal = load_transform_yaml(default_config_path("hand_eye.yaml"))
    rows_int, rows_he, rows_noise, timing = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            T_truth = perturb_T(nominal, 1.0, np.deg2rad(1.0), np.random.default_rng(seed))
            folder = Path(tmp) / f"s{seed}"
            t0 = time.perf_counter()
            s = make_synthetic_set(folder, truth_cam, T_truth, spec, n_poses=args.poses, tilt_max_rad=0.45,
                                   seed=seed)
            t_render = (time.perf_counter() - t0) / args.poses
            t0 = time.perf_counter()
            res = calibrate_folder(folder, spec)
            t_int = time.perf_counter() - t0
            c = res.camera
            rows_int.append((seed, 100 * (c.fx / truth_cam.fx - 1), 100 * (c.fy / truth_cam.fy - 1),
                             c.cx - truth_cam.cx, c.cy - truth_cam.cy, res.rms_px))
            t0 = time.perf_counter()
            views, _ = load_views(folder, folder / "poses.jsonl", c, spec)
            he = calibrate_hand_eye(views, c, METHODS)
            t_he = time.perf_counter() - t0
            timing.append((t_render, t_int, t_he))
            exact = [View(v.name, v.T_base_tool, v.object_points, truth_cam.project_T(T, v.object_points), T, 0.0)
                     for v, T in zip(views, s.T_cam_board, strict=True)]
            he_exact = calibrate_hand_eye(exact, truth_cam, METHODS)
            for m, me in zip(he.methods, he_exact.methods, strict=True):
                rows_he.append((seed, m.method, *transform_error(m.T_tool_cam, T_truth),
                                *transform_error(me.T_tool_cam, T_truth)))
            rows_he.append((seed, "refined", *transform_error(he.T_tool_cam, T_truth),
                            *transform_error(he_exact.T_tool_cam, T_truth)))
            for sigma in (0.0, 10.0, 20.0, 40.0, 60.0):
                nf = Path(tmp) / f"n{seed}_{sigma:g}"
                make_synthetic_set(nf, truth_cam, T_truth, spec, n_poses=args.poses, tilt_max_rad=0.45, seed=seed,
                                   options=RenderOptions(noise_sigma=sigma))
                v2, missing = load_views(nf, nf / "poses.jsonl", truth_cam, spec)
                r2 = calibrate_hand_eye(v2, truth_cam, ("horaud",))
                rows_noise.append((seed, sigma, len(missing), r2.rms_px, *transform_error(r2.T_tool_cam, T_truth)))

    print(f"### Intrinsics ({args.width}x{args.height}, {args.poses} robot poses, {spec})\n")
    print("| seed | fx err % | fy err % | cx err px | cy err px | RMS px |\n|---|---|---|---|---|---|")
    for r in rows_int:
        print(f"| {r[0]} | {r[1]:+.3f} | {r[2]:+.3f} | {r[3]:+.3f} | {r[4]:+.3f} | {r[5]:.3f} |")
    print("\n### Hand-eye T_tool_cam error vs truth (camera from the same images)\n")
    print("| seed | method | images: mm | images: deg | exact poses: mm | exact poses: deg |")
    print("|---|---|---|---|---|---|")
    for r in rows_he:
        print(f"| {r[0]} | {r[1]} | {r[2]:.4f} | {r[3]:.4f} | {r[4]:.1e} | {r[5]:.1e} |")
    print("\n### Hand-eye (horaud + refinement) vs Gaussian pixel noise (truth camera; board contrast 205 levels)\n")
    print("| seed | noise sigma | views lost | refine RMS px | error mm | error deg |\n|---|---|---|---|---|---|")
    for r in rows_noise:
        print(f"| {r[0]} | {r[1]:g} | {r[2]} | {r[3]:.3f} | {r[4]:.4f} | {r[5]:.4f} |")
    t = np.mean(timing, axis=0)
    print("\n### Timings (mean over seeds)\n")
    print("| render one image s | intrinsics (detect x2 + calibrate) s | hand-eye all methods + refine s |")
    print("|---|---|---|")
    print(f"| {t[0]:.3f} | {t[1]:.2f} | {t[2]:.2f} |")


if __name__ == "__main__":
    main()
