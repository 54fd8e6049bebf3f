"""Validation of the monocular hub measurement (`colibri_dock.perception.hub_fit.hub_major_from_image`) on
rendered frames: the generator's scene (Cycles) from the start poses of simulated docking
trials and from approach poses (the tool aligned with the trocar axis, its tip `--approach`
mm above the TEP, as during the planner's approach), the true TEP pixel and axis given; the
measured hub major axis compared with the exact projection `depth.hub_major_px` and the implied
depth error. Then the same with the TEP pixel and the axis perturbed as the networks' errors
(`--tep-sigma-px` per coordinate, `--axis-sigma-deg`), and the time per call at the render size
and on the frame resized to `--time-size` (the runtime's 1280x720).

    .venv/bin/python benchmarks/dock_hub_measure.py [--frames 8] [--approach 8,3,1] [--size 640x360]
        [--samples 2] [--perturb 4] [--cache frames.npz]

`--cache FILE` stores the rendered frames (and reuses them when FILE exists, so the measurement
can be rerun without Blender). Prints markdown tables (per frame and the summary).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def _render_frames(args, W: int, H: int) -> dict:
    from colibri_core.kinematics import Kinematics
    from colibri_core.transforms import invert_T
    from colibri_dock.config import DockConfig
    from colibri_dock.sim.trial import load_sim_setup
    from colibri_dock.sim.world import sample_trial
    from colibri_gen.renderer import SceneRenderer

    cfg = DockConfig()
    camera, geometry, robot_cfg, T_tool_cam = load_sim_setup(cfg)
    kin = Kinematics(robot_cfg)
    heights = [float(x) for x in args.approach.split(",") if x.strip()]
    renderer = SceneRenderer(camera=camera, width=W, height=H, engine="cycles", samples=args.samples)
    names, rgbs, teps, Ts = [], [], [], []
    try:
        for i in range(args.frames):
            spec = sample_trial(cfg.sim, kin, camera, geometry, T_tool_cam, seed=args.seed, index=i)
            T_bt = spec.T_base_trocar(0.0)
            poses = [("start", kin.forward(spec.q_start))]
            for h in heights:  # approach: tool -Z along the trocar axis, tip h mm above the TEP
                T = np.eye(4)
                T[:3, :3] = T_bt[:3, :3] @ np.diag([1.0, -1.0, -1.0])
                T[:3, 3] = T_bt[:3, 3] + h * T_bt[:3, 2]
                poses.append((f"tip {h:g} mm", T))
            for name, T_base_tool in poses:
                T_cam_trocar = invert_T(T_base_tool @ spec.T_tool_cam_true) @ T_bt
                T_cam_eye = T_cam_trocar @ np.linalg.inv(spec.T_eye_trocar)
                res = renderer.render(T_cam_eye, spec.T_eye_trocar, T_cam_tool=invert_T(spec.T_tool_cam_true))
                names.append(f"{i}|{name}")
                rgbs.append(res.rgb)
                teps.append(np.asarray(res.tep_px, float))
                Ts.append(T_cam_trocar)
    finally:
        renderer.close()
    return {"names": np.array(names), "rgb": np.stack(rgbs), "tep_px": np.stack(teps), "T_cam_trocar": np.stack(Ts)}


def _perturbed_axis(axis: np.ndarray, angle: float, rng: np.random.Generator) -> np.ndarray:
    """``axis`` tilted by ``angle`` rad towards a random perpendicular direction."""
    v = rng.normal(size=3)
    v -= (v @ axis) * axis
    v /= np.linalg.norm(v)
    return np.cos(angle) * axis + np.sin(angle) * v


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=8, help="trials (each: its start pose and the approach poses)")
    ap.add_argument("--approach", default="8,3,1", help="approach poses: tip heights above the TEP, mm ('' none)")
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--samples", type=int, default=2)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--range", default="15,120", help="distance search range of the fit, mm")
    ap.add_argument("--perturb", type=int, default=4, help="perturbed TEP/axis draws per frame (0: none)")
    ap.add_argument("--tep-sigma-px", type=float, default=1.0, help="TEP error per coordinate, px at 1280x720")
    ap.add_argument("--axis-sigma-deg", type=float, default=2.5, help="axis error (fixed tilt angle), deg")
    ap.add_argument("--time-size", default="1280x720", help="also time each call on the frame resized to this")
    ap.add_argument("--cache", default=None, help="npz of rendered frames: reused when it exists, else written")
    args = ap.parse_args()
    W, H = (int(x) for x in args.size.lower().split("x"))
    import cv2

    from colibri_dock.config import DockConfig
    from colibri_dock.perception.geometry import hub_depth, hub_major_px
    from colibri_dock.perception.hub_fit import _fit_hub
    from colibri_dock.sim.trial import load_sim_setup

    cfg = DockConfig()
    camera, geometry, _robot_cfg, _T_tool_cam = load_sim_setup(cfg)
    D = geometry.trocar.hub_diameter_mm
    cache = Path(args.cache) if args.cache else None
    if cache is not None and cache.exists():
        data = dict(np.load(cache))
        H, W = data["rgb"].shape[1:3]
    else:
        data = _render_frames(args, W, H)
        if cache is not None:
            np.savez_compressed(cache, **data)
    cam_s = camera.scaled(W, H)
    TW, TH = (int(x) for x in args.time_size.lower().split("x"))
    cam_t = camera.scaled(TW, TH)
    lo, hi = (float(x) for x in args.range.split(","))
    kw = {"distance_range_mm": (lo, hi), "trocar": geometry.trocar}
    print(f"## Hub measurement on renders ({W}x{H}, Cycles {args.samples} spp; search range {args.range} mm)\n")
    print(f"true TEP + axis; perturbed: TEP +N(0, {args.tep_sigma_px:g} px at 1280x720) per coordinate, axis tilted "
          f"{args.axis_sigma_deg:g} deg, {args.perturb} draws per frame; time per call at {W}x{H} and {TW}x{TH}\n")
    print("| trial | pose | distance mm | true major px | measured px | rel. error | depth error mm | quality | "
          f"perturbed: median / max rel. error, rejected | ms {W}x{H} | ms {TW}x{TH} |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    rel, rel_p, rejected_p, n_p, t_s, t_t, none = [], [], 0, 0, [], [], 0
    tep_sigma = args.tep_sigma_px * W / 1280.0
    for name, rgb, tep_px, T in zip(data["names"], data["rgb"], data["tep_px"], data["T_cam_trocar"], strict=True):
        trial, pose = str(name).split("|")
        tep_cam, axis_cam = T[:3, 3], T[:3, 2]
        dist = float(np.linalg.norm(tep_cam))
        truth = hub_major_px(cam_s, tep_cam, axis_cam, D)
        t0 = time.perf_counter()
        fit = _fit_hub(rgb, cam_s, tep_px, axis_cam, D, **kw)
        t_s.append(time.perf_counter() - t0)
        big = cv2.resize(rgb, (TW, TH), interpolation=cv2.INTER_LINEAR)
        tep_big = (tep_px + 0.5) * np.array([TW / W, TH / H]) - 0.5
        t0 = time.perf_counter()
        _fit_hub(big, cam_t, tep_big, axis_cam, D, **kw)
        t_t.append(time.perf_counter() - t0)
        errs = []
        for _ in range(args.perturb):
            px = tep_px + rng.normal(0.0, tep_sigma, 2)
            ax = _perturbed_axis(axis_cam, np.deg2rad(args.axis_sigma_deg), rng)
            fp = _fit_hub(rgb, cam_s, px, ax, D, **kw)
            n_p += 1
            if fp.major_px is None:
                rejected_p += 1
            else:
                errs.append(fp.major_px / truth - 1.0)
        rel_p += errs
        pert = (f"{100 * np.median(np.abs(errs)):.1f} / {100 * np.max(np.abs(errs)):.1f} %, "
                f"{args.perturb - len(errs)}") if errs else f"-, {args.perturb}"
        times = f"{1e3 * t_s[-1]:.1f} | {1e3 * t_t[-1]:.1f}"
        if fit.major_px is None:
            none += 1
            print(f"| {trial} | {pose} | {dist:.1f} | {truth:.1f} | - ({fit.reason}) | - | - | 0 | {pert} | {times} |")
            continue
        r = fit.major_px / truth - 1.0
        rel.append(r)
        d_est = hub_depth(cam_s, tep_px, axis_cam, fit.major_px, D)
        print(f"| {trial} | {pose} | {dist:.1f} | {truth:.1f} | {fit.major_px:.1f} | {100 * r:+.1f} % | "
              f"{d_est - dist:+.2f} | {fit.quality:.2f} | {pert} | {times} |", flush=True)
    print()
    if rel:
        a = np.abs(np.asarray(rel))
        print(f"true TEP/axis: median |relative error| {100 * np.median(a):.1f} %, max {100 * a.max():.1f} % over "
              f"{len(a)} frames, {none} rejected (the planner assumes {100 * cfg.depth.hub_rel_sigma:.0f} % per frame)")
    if rel_p:
        a = np.abs(np.asarray(rel_p))
        print(f"\nperturbed TEP/axis: median |relative error| {100 * np.median(a):.1f} %, p95 "
              f"{100 * np.percentile(a, 95):.1f} %, max {100 * a.max():.1f} % over {len(a)} fits, "
              f"{rejected_p} of {n_p} rejected")
    print(f"\ntime per call: median {1e3 * np.median(t_s):.1f} ms at {W}x{H}, {1e3 * np.median(t_t):.1f} ms "
          f"(p90 {1e3 * np.percentile(t_t, 90):.1f}) at {TW}x{TH}")


if __name__ == "__main__":
    main()
