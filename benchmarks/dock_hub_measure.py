"""Validation of the monocular hub measurement (`colibri_dock.depth.hub_major_from_image`) on
rendered frames: the generator's scene (Cycles) from the start poses of simulated docking
trials, the true TEP pixel and axis given, the measured hub major axis compared with the exact
projection `depth.hub_major_px` and the implied depth error.

    .venv/bin/python benchmarks/dock_hub_measure.py [--frames 8] [--size 640x360] [--samples 2]

Prints a markdown table (per frame and the summary).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--samples", type=int, default=2)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--range", default="15,120", help="distance search range of the edge fit, mm")
    args = ap.parse_args()
    W, H = (int(x) for x in args.size.lower().split("x"))
    from colibri_core.kinematics import Kinematics
    from colibri_core.transforms import invert_T
    from colibri_dock.config import DockConfig
    from colibri_dock.depth import hub_depth, hub_major_from_image, hub_major_px
    from colibri_dock.sim.trial import load_sim_setup
    from colibri_dock.sim.world import sample_trial
    from colibri_gen.renderer import SceneRenderer

    cfg = DockConfig()
    camera, geometry, robot_cfg, T_tool_cam = load_sim_setup(cfg)
    kin = Kinematics(robot_cfg)
    cam_s = camera.scaled(W, H)
    D = geometry.trocar.hub_diameter_mm
    renderer = SceneRenderer(camera=camera, width=W, height=H, engine="cycles", samples=args.samples)
    print(f"## Hub measurement on renders ({W}x{H}, Cycles {args.samples} spp; true TEP + axis given; "
          f"search range {args.range} mm)\n")
    print("| trial | distance mm | true major px | measured px | rel. error | depth error mm | s |")
    print("|---|---|---|---|---|---|---|")
    rel = []
    for i in range(args.frames):
        spec = sample_trial(cfg.sim, kin, camera, geometry, T_tool_cam, seed=args.seed, index=i)
        T_base_cam = kin.forward(spec.q_start) @ spec.T_tool_cam_true
        T_cam_trocar = invert_T(T_base_cam) @ spec.T_base_trocar(0.0)
        T_cam_eye = T_cam_trocar @ np.linalg.inv(spec.T_eye_trocar)
        t0 = time.perf_counter()
        res = renderer.render(T_cam_eye, spec.T_eye_trocar, T_cam_tool=invert_T(spec.T_tool_cam_true))
        tep_cam, axis_cam = T_cam_trocar[:3, 3], T_cam_trocar[:3, 2]
        truth = hub_major_px(cam_s, tep_cam, axis_cam, D)
        tep_px = np.asarray(res.tep_px, float)
        lo, hi = (float(x) for x in args.range.split(","))
        major, _score = hub_major_from_image(res.rgb, cam_s, tep_px, axis_cam, D, distance_range_mm=(lo, hi))
        if i == 0:
            import cv2

            cv2.imwrite("/tmp/hub_frame0.png", cv2.cvtColor(res.rgb, cv2.COLOR_RGB2BGR))
        dt = time.perf_counter() - t0
        dist = float(np.linalg.norm(tep_cam))
        if major is None:
            print(f"| {i} | {dist:.1f} | {truth:.1f} | - | - | - | {dt:.0f} |")
            continue
        major_s = major  # in the pixels of the camera passed (the render's)
        r = major_s / truth - 1.0
        rel.append(r)
        d_est = hub_depth(cam_s, tep_px, axis_cam, major_s, D)
        print(f"| {i} | {dist:.1f} | {truth:.1f} | {major_s:.1f} | {100 * r:+.1f} % | {d_est - dist:+.2f} | {dt:.0f} |",
              flush=True)
    if rel:
        a = np.abs(np.asarray(rel))
        print(f"\nmedian |relative error| {100 * np.median(a):.1f} %, max {100 * a.max():.1f} % over {len(a)} frames "
              f"(the planner assumes {100 * cfg.depth.hub_rel_sigma:.0f} % per frame)")


if __name__ == "__main__":
    main()
