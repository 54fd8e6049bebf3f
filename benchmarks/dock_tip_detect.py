"""Validation of the instrument-tip measurement (`colibri_dock.perception.tip.TipDetector`) on
rendered frames of the generator's scene (Cycles), with the instrument attached at a TRUE
hand-eye that differs from the calibrated one the detector is given.

Frames: the start poses of simulated docking trials (`colibri_dock.sim.world.sample_trial`)
and approach poses (the tool along the trocar axis, its tip `--approach` mm above the TEP, so
the hub and its lumen lie right behind the tip), each rendered once per hand-eye error set:
the true `T_tool_cam` is the calibrated one perturbed by N(0, k * 0.05 mm) per axis and
N(0, k * 0.1 deg) rotation per axis, for each k in `--error-scales` (default 1 and 3). Plus
`--empty` frames without the instrument (every detection there is a false one).
Appearance: `neutral` (the simulator's default look) or `random` (the dataset generator's
randomized materials, lights, backgrounds, noise/blur/JPEG per frame).

Reports per set: detection rate, the tip error (detected - true projected tool origin, px:
median, p95, max, mean signed x and y = bias), the calibrated prediction's error for
comparison, and the time per call.

    .venv/bin/python benchmarks/dock_tip_detect.py [--frames 10] [--approach 5,2,0.5] [--size 640x360]
        [--samples 2] [--seed 7] [--error-scales 1,3] [--empty 2] [--appearance neutral] [--cache f.npz]

`--cache FILE` stores the rendered frames (and reuses them when FILE exists). Prints markdown.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

T_SIGMA_MM = 0.05
R_SIGMA_RAD = np.deg2rad(0.1)


def render_frames(args, W: int, H: int) -> dict:
    from colibri_core.kinematics import Kinematics
    from colibri_core.transforms import invert_T
    from colibri_dock.config import DockConfig
    from colibri_dock.sim.trial import load_sim_setup
    from colibri_dock.sim.world import perturb_transform, sample_trial
    from colibri_gen.config import load_gen_config
    from colibri_gen.renderer import SceneRenderer
    from colibri_gen.sampling import sample_frame_params

    cfg = DockConfig()
    camera, geometry, robot_cfg, T_tool_cam = load_sim_setup(cfg)
    kin = Kinematics(robot_cfg)
    heights = [float(x) for x in args.approach.split(",") if x.strip()]
    scales = [float(x) for x in args.error_scales.split(",") if x.strip()]
    gen_cfg = load_gen_config() if args.appearance == "random" else None
    renderer = SceneRenderer(camera=camera, width=W, height=H, engine="cycles", samples=args.samples)
    out = {k: [] for k in ("names", "set", "rgb", "T_tool_cam_true", "kind")}
    try:
        n_total = args.frames * len(scales) + args.empty
        for j in range(n_total):
            i = j % args.frames if j < args.frames * len(scales) else j - args.frames * len(scales)
            empty = j >= args.frames * len(scales)
            scale = 0.0 if empty else scales[j // args.frames]
            spec = sample_trial(cfg.sim, kin, camera, geometry, T_tool_cam, seed=args.seed, index=i)
            rng = np.random.default_rng([args.seed, j, 11])
            T_true = perturb_transform(T_tool_cam, scale * T_SIGMA_MM, scale * R_SIGMA_RAD, rng)
            T_bt = spec.T_base_trocar(0.0)
            poses = [("start", kin.forward(spec.q_start))]
            for h in heights:  # approach: tool -Z along the trocar axis, tip h mm above the TEP
                T = np.eye(4)
                T[:3, :3] = T_bt[:3, :3] @ np.diag([1.0, -1.0, -1.0])
                lateral = rng.normal(0.0, 0.1, 2)  # the planner's residual offset from the axis
                T[:3, 3] = T_bt[:3, 3] + h * T_bt[:3, 2] + T_bt[:3, :2] @ lateral
                poses.append((f"tip {h:g} mm", T))
            if empty:
                poses = poses[:2]
            for name, T_base_tool in poses:
                T_cam_trocar = invert_T(T_base_tool @ T_true) @ T_bt
                T_cam_eye = T_cam_trocar @ invert_T(spec.T_eye_trocar)
                params = None
                if gen_cfg is not None:
                    params = sample_frame_params(gen_cfg, args.seed, 1000 * j + len(out["names"])).to_dict()
                res = renderer.render(T_cam_eye, spec.T_eye_trocar, params=params,
                                      T_cam_tool=None if empty else invert_T(T_true))
                out["names"].append(f"{i}|{name}")
                out["set"].append("empty" if empty else f"{scale:g}x")
                out["kind"].append("start" if name == "start" else "approach")
                out["rgb"].append(res.rgb)
                out["T_tool_cam_true"].append(T_true)
    finally:
        renderer.close()
    return {k: np.array(v) if k != "rgb" else np.stack(v) for k, v in out.items()}


def _stats(err: np.ndarray) -> dict:
    if len(err) == 0:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan"), "bx": float("nan"),
                "by": float("nan")}
    e = np.linalg.norm(err, axis=1)
    return {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)), "max": float(e.max()),
            "bx": float(err[:, 0].mean()), "by": float(err[:, 1].mean())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10, help="trials per error set (start + approach poses each)")
    ap.add_argument("--approach", default="5,2,0.5", help="approach poses: tip heights above the TEP, mm")
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--samples", type=int, default=2)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--error-scales", default="1,3", help="hand-eye error sets, multiples of 0.05 mm + 0.1 deg")
    ap.add_argument("--empty", type=int, default=2, help="trials rendered without the instrument")
    ap.add_argument("--appearance", choices=["neutral", "random"], default="neutral")
    ap.add_argument("--repeat", type=int, default=5, help="timed detect() calls per frame")
    ap.add_argument("--cache", default=None, help="npz of rendered frames: reused when it exists, else written")
    ap.add_argument("--per-frame", action="store_true", help="also print one row per frame")
    args = ap.parse_args()
    W, H = (int(x) for x in args.size.lower().split("x"))

    from colibri_core.transforms import invert_T
    from colibri_dock.config import DockConfig
    from colibri_dock.perception.tip import TipDetector
    from colibri_dock.sim.trial import load_sim_setup

    camera, _, _, T_tool_cam = load_sim_setup(DockConfig())
    if args.cache and Path(args.cache).is_file():
        data = dict(np.load(args.cache))
    else:
        t0 = time.time()
        data = render_frames(args, W, H)
        print(f"rendered {len(data['names'])} frames in {time.time() - t0:.0f} s")
        if args.cache:
            np.savez_compressed(args.cache, **data)
    H, W = data["rgb"].shape[1:3]
    cam = camera.scaled(W, H)
    det = TipDetector(camera, T_tool_cam)
    tip_pred = cam.project(invert_T(T_tool_cam)[:3, 3][None])[0]
    rows = []
    for k in range(len(data["names"])):
        rgb = data["rgb"][k]
        truth = cam.project(invert_T(data["T_tool_cam_true"][k])[:3, 3][None])[0]
        obs = det.detect(rgb)
        ts = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            det.detect(rgb)
            ts.append(time.perf_counter() - t)
        rows.append({"name": str(data["names"][k]), "set": str(data["set"][k]), "kind": str(data["kind"][k]),
                     "truth": truth, "pred_err": tip_pred - truth,
                     "err": None if obs is None else obs.tip_px - truth, "score": None if obs is None else obs.score,
                     "ms": 1e3 * float(np.median(ts)), "reason": det.last_debug.get("reason", "")})
    print(f"\n### Tip detection, {W}x{H}, {args.samples} samples, appearance {args.appearance}, seed {args.seed}\n")
    print("| set | frames | detected | tip err median px | p95 | max | bias x | bias y | prediction err median | "
          "p95 | max | ms/call median |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    groups = []
    for s in dict.fromkeys(r["set"] for r in rows):
        for kind in ("start", "approach", "all"):
            sel = [r for r in rows if r["set"] == s and (kind == "all" or r["kind"] == kind)]
            if sel and not (s == "empty" and kind != "all"):
                groups.append((f"{s} {kind}" if s != "empty" else "no instrument (false detections)", sel))
    for label, sel in groups:
        det_rows = [r for r in sel if r["err"] is not None]
        st = _stats(np.array([r["err"] for r in det_rows]).reshape(-1, 2))
        ms = np.median([r["ms"] for r in sel])
        if label.startswith("no instrument"):
            print(f"| {label} | {len(sel)} | {len(det_rows)} | | | | | | | | | {ms:.1f} |")
            continue
        sp = _stats(np.array([r["pred_err"] for r in sel]))
        rate = 100 * len(det_rows) / len(sel)
        print(f"| {label} | {len(sel)} | {len(det_rows)} ({rate:.0f}%) | {st['median']:.2f} | {st['p95']:.2f} | "
              f"{st['max']:.2f} | {st['bx']:+.2f} | {st['by']:+.2f} | {sp['median']:.2f} | "
              f"{sp['p95']:.2f} | {sp['max']:.2f} | {ms:.1f} |")
    if args.per_frame:
        print("\n| frame | set | prediction err px | detected err px | score | ms | reason |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            e = "-" if r["err"] is None else f"{np.linalg.norm(r['err']):.2f} ({r['err'][0]:+.2f}, {r['err'][1]:+.2f})"
            sc = "-" if r["score"] is None else f"{r['score']:.2f}"
            print(f"| {r['name']} | {r['set']} | {np.linalg.norm(r['pred_err']):.2f} | {e} | {sc} | {r['ms']:.1f} | "
                  f"{r['reason']} |")


if __name__ == "__main__":
    main()
