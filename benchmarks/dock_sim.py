"""Docking benchmark: `sim --trials N` with noisy perception and realistic calibration error
(goals: >= 99 % success, 0 safety violations, time <= 1.3x time-optimal, median < 20 s), the
depth variants (ray / hub / fused, with and without depth-scheduled speed), a few `render`
trials when exported models exist, and the learned perception's rate on CPU at 1280x720.

    .venv/bin/python benchmarks/dock_sim.py [--trials 200] [--models DIR] [--variants]

Prints markdown tables; run it alone on the machine for timings.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from colibri_dock.config import DockConfig
from colibri_dock.sim.metrics import summarize
from colibri_dock.sim.trial import run_simulation


def realistic_config() -> DockConfig:
    cfg = DockConfig()
    cfg.sim.hand_eye_translation_sigma_mm = 0.05     # per axis
    cfg.sim.hand_eye_rotation_sigma_rad = np.deg2rad(0.1)
    return cfg


def row(name: str, s: dict, wall: float) -> str:
    lo, hi = s["success_ci95"]
    t, r, lat, ang = s["time_to_dock_s"], s["ratio_to_optimal"], s["lateral_error_mm"], s["axis_error_deg"]

    def f(x, p=2):
        return "-" if x is None else f"{x:.{p}f}"

    return (f"| {name} | {s['successes']}/{s['trials']} ({100 * s['success_rate']:.1f} %, CI {100 * lo:.1f}-"
            f"{100 * hi:.1f}) | {f(t['median'])} / {f(t['p95'])} | {f(r['median'])} / {f(r['p95'])} | "
            f"{f(lat['median'], 3)} / {f(lat['p95'], 3)} | {f(ang['median'])} / {f(ang['p95'])} | {s['pauses']} | "
            f"{s['safety_violations']} | {wall:.0f} |")


HEADER = ("| setting | success (95 % Wilson) | time to dock s, median / p95 | ratio to optimal, median / p95 | "
          "lateral mm, median / p95 | axis deg, median / p95 | pauses | safety violations | wall s |\n"
          "|---|---|---|---|---|---|---|---|---|")


def tip_cell(s: dict) -> str:
    """The planner's tip pixel vs the true one, after its correction and from the calibration alone."""
    a, b = s.get("tip_residual_px", {}), s.get("tip_calibration_error_px", {})
    if not a or a.get("median") is None:
        return "-"
    return f"{a['median']:.2f} / {a['p95']:.2f} (calibration {b['median']:.2f} / {b['p95']:.2f})"


def perception_rate(models: str, seconds: float = 10.0) -> str:
    from colibri_dock.cameras.base import Frame
    from colibri_dock.perception import make_perception
    from colibri_dock.sim.trial import load_sim_setup

    cfg = DockConfig()
    camera, geometry, _, _ = load_sim_setup(cfg)
    out = ["| backend | frames/s at 1280x720 | detector ms | regressor ms | hub fit ms |", "|---|---|---|---|---|"]
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    for backend in ("onnx", "torch"):
        cfg.perception.learned.backend = backend
        try:
            p = make_perception("learned", camera, geometry.trocar, cfg.perception, models_dir=models)
        except Exception as exc:  # noqa: BLE001
            out.append(f"| {backend} | unavailable: {exc} | | | |")
            continue
        n, t0, tim = 0, time.perf_counter(), []
        while time.perf_counter() - t0 < seconds:
            p.process(frame=Frame(rgb, n / 30, n))
            tim.append(getattr(p, "timings", {}))
            n += 1
        rate = n / (time.perf_counter() - t0)

        def ms(k, tim=tim):
            v = [t[k] for t in tim if k in t]
            return f"{1000 * np.median(v):.1f}" if v else "-"

        out.append(f"| {backend} | {rate:.1f} | {ms('detector_s')} | {ms('regressor_s')} | {ms('hub_s')} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--models", default=None)
    ap.add_argument("--ray-trials", type=int, default=None, help="trials for ray-only depth (default --trials)")
    ap.add_argument("--render-trials", type=int, default=3)
    ap.add_argument("--variants", action="store_true",
                    help="also depth ray/hub, no depth-speed, round-1/2 planners, hub bias (trials/4 each)")
    args = ap.parse_args()
    print("## Docking simulation (noisy perception, hand-eye error 0.05 mm + 0.1 deg per axis)\n")
    print(HEADER)
    staged = {"overlap_approach": False, "decel_mm_s2": 0.0, "acquire_frames": 5, "gain_rot": 5.0}
    def bias(b: float) -> dict:
        return {"perception": {"noisy": {"hub_bias_rel_sigma": b}}}

    round2 = {"pass_through": False, "overlap_axis_rad": 0.349, "overlap_lateral_mm": 6.0, "limit_fraction": 0.9,
              "accel_fraction": 0.8, "v_max_mm_s": 4.5}
    twice = {"sim": {"hand_eye_translation_sigma_mm": 0.1, "hand_eye_rotation_sigma_rad": float(np.deg2rad(0.2))}}
    settings = [("noisy, fused depth, overlapped stages (default)", {}, args.trials),
                ("noisy, ray depth only (paper)", {"depth": {"mode": "ray"}}, args.ray_trials or args.trials)]
    if args.variants:
        n = max(10, args.trials // 4)
        settings += [("noisy, fused, sequential stages (round 1)", {"planner": staged}, n),
                     ("noisy, ray, sequential stages", {"depth": {"mode": "ray"}, "planner": staged}, n),
                     ("noisy, hub depth", {"depth": {"mode": "hub"}}, n),
                     ("noisy, fused, no depth speed (steady 1 mm/s)", {"planner": {"use_depth_speed": False}}, n),
                     ("oracle", {"perception": {"kind": "oracle"}}, n),
                     ("noisy, fused, round-2 planner (stop at the TEP, scaled overlap, caps 0.9 / 0.8, 3 s window)",
                      {"planner": round2, "depth": {"window_s": 3.0}}, n),
                     ("noisy, fused, pass-through without overshoot",
                      {"planner": {"pass_through_overshoot_sigma": 0.0}}, n),
                     ("noisy, fused, hub bias 0.5 % per trial", bias(0.005), n),
                     ("noisy, fused, hub bias 2 % per trial", bias(0.02), n),
                     ("noisy, fused, no tip correction (hand-eye as calibrated; round 3)",
                      {"planner": {"tip": {"enabled": False}}}, n),
                     ("noisy, fused, tip correction without waiting for it (wait_s 0)",
                      {"planner": {"tip": {"wait_s": 0.0}}}, n),
                     ("noisy, fused, tip detector 3x worse (sigma 3 px, bias 3 px, 30 % seen, 10 % outliers of 20 px)",
                      {"perception": {"noisy": {"tip_sigma_px": 3.0, "tip_bias_sigma_px": 3.0, "tip_detect_prob": 0.3,
                                                "tip_outlier_prob": 0.1, "tip_outlier_sigma_px": 20.0}}}, n),
                     ("noisy, fused, hand-eye error 2x (0.1 mm + 0.2 deg per axis)", twice, n),
                     ("noisy, fused, hand-eye error 2x, no tip correction",
                      {**twice, "planner": {"tip": {"enabled": False}}}, n),
                     ("noisy, fused, hand-eye error as calibrated in issue 8 (0.03 mm + 0.03 deg per axis)",
                      {"sim": {"hand_eye_translation_sigma_mm": 0.03,
                               "hand_eye_rotation_sigma_rad": float(np.deg2rad(0.03))}}, n)]
    stage_rows = []
    for name, over, n in settings:
        cfg = realistic_config()
        from colibri_core.config import deep_update

        cfg = DockConfig.model_validate(deep_update(cfg.model_dump(), over))
        kind = "oracle" if over.get("perception", {}).get("kind") == "oracle" else "noisy"
        t0 = time.perf_counter()
        res = run_simulation(cfg, n, args.seed, perception=kind)
        s = summarize(res)
        print(row(f"{name}, {n} trials", s, time.perf_counter() - t0), flush=True)
        st = s["stage_time_s"]
        stage_rows.append(f"| {name} | " + " | ".join(
            "-" if st[k]["median"] is None else f"{st[k]['median']:.2f} / {st[k]['p95']:.2f}"
            for k in ("acquire", "align_axis", "align_xy", "approach", "insert"))
            + f" | {s['time_optimal_s']['median']:.2f} | {s['ratio_to_capped_optimal']['median']:.2f} | "
            + tip_cell(s) + " |")
    print("\n## Time per stage (successful trials, s, median / p95)\n")
    print("| setting | acquire | align_axis | align_xy | approach | insert | time-optimal s, median "
          "| ratio to optimal with the tip-speed cap, median | tip pixel error px after / before the correction, "
          "median / p95 |")
    print("|---|---|---|---|---|---|---|---|---|")
    print("\n".join(stage_rows))
    if args.models:
        t0 = time.perf_counter()
        res = run_simulation(realistic_config(), args.render_trials, args.seed, perception="render",
                             models_dir=args.models, render_options={"width": 320, "height": 180, "samples": 2,
                                                                     "engine": "cycles"})
        print(row(f"render + exported models, {args.render_trials} trials", summarize(res),
                  time.perf_counter() - t0))
        print("\n## Perception rate (learned, CPU)\n")
        print(perception_rate(args.models))


if __name__ == "__main__":
    main()
