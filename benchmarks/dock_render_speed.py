"""Render-in-the-loop speed (issue 14.2): what one ``colibri-dock sim --perception render`` frame
costs with each shortcut, and what the shortcuts do to the estimates and the docking.

``frames`` (no trained models needed): the poses of real trials (the noisy-perception simulation,
same seeds), rendered at the rig's size the way each setting would: whole frames (Cycles), and
foveated frames (colibri_dock/cameras/foveated.py) with the windows a tracking learned perception
reads (its model fit locked at the true distance; a whole-frame pass every
``tracking_full_every`` frames; the tip window on its schedule while the planner wants the tip).
``--models`` gives the read geometry (detector window, axis crop) and times the perception.

``loop`` (trained models): closed-loop trials per setting, the docking result and the time; with
``--shadow K`` every K-th foveated frame is also rendered whole and perceived from the same
perception state: the TEP / axis difference is the foveation's own effect on the estimate.

    .venv/bin/python benchmarks/dock_render_speed.py frames --models DIR --trials 3 --size 1280x720
    .venv/bin/python benchmarks/dock_render_speed.py loop --models DIR --trials 4 --settings full,foveated
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

SETTINGS = {  # name -> FoveaConfig fields (see colibri_dock.cameras.foveated.FoveaConfig)
    "full": {"mode": "full", "skip_stages": [], "reuse_px": 0.0},
    "full-noinsert": {"mode": "full", "reuse_px": 0.0},
    "foveated": {},
    "foveated-reuse0.25": {"reuse_px": 0.25},
    "foveated-reuse0.5": {"reuse_px": 0.5},
    "foveated-1spp-denoise": {"window_samples": 1, "window_denoise": True},
}


def load():
    from colibri_core.kinematics import Kinematics
    from colibri_dock.config import load_dock_config
    from colibri_dock.sim.trial import load_sim_setup

    cfg = load_dock_config(None)
    camera, geometry, robot_cfg, T_tool_cam = load_sim_setup(cfg)
    return cfg, camera, geometry, Kinematics(robot_cfg), T_tool_cam


def machine() -> str:
    return f"load average {' / '.join(f'{x:.1f}' for x in os.getloadavg())}, {os.cpu_count()} cores"


# ----------------------------------------------------------------------------- frames: the render side
def trajectories(trials: int, seed: int) -> list[dict]:
    """Per trial: its spec and per cycle (t, stage, T_cam_trocar, planner wants the tip), from the
    noisy-perception simulation (the planner's real motion, fast)."""
    from colibri_core.transforms import invert_T
    from colibri_dock.sim.trial import run_simulation
    from colibri_dock.sim.world import sample_trial

    cfg, camera, geometry, kin, T_tool_cam = load()
    out: dict[int, dict] = {}

    def observer(t, now, q, estimate, step, robot_state, planner, safety, frame, world, trial):
        T_bt, T_tc = world
        rec = out.setdefault(trial, {"cycles": []})
        rec["cycles"].append((t, planner.stage.value, invert_T(kin.forward(q) @ T_tc) @ T_bt, planner.wants_tip))

    t0 = time.perf_counter()
    res = run_simulation(cfg, trials, seed, perception="noisy", observer=observer)
    sim_s = (time.perf_counter() - t0) / max(1, sum(r.cycles for r in res))
    for r in res:
        out[r.index]["spec"] = sample_trial(cfg.sim, kin, camera, geometry, T_tool_cam, seed=seed, index=r.index)
        out[r.index]["outcome"] = r.outcome
        out[r.index]["sim_s_per_cycle"] = sim_s
    return [out[k] for k in sorted(out)]


def frames(args) -> str:
    from colibri_dock.cameras.foveated import FoveaConfig, FoveatedRenderCamera, PerceptionReads, image_motion_px
    from colibri_dock.perception import make_perception

    cfg, camera, geometry, kin, T_tool_cam = load()
    cfg.perception.learned.min_confidence = 0.0   # untrained models: keep tracking (the cost of a tracking frame)
    W, H = (int(x) for x in args.size.split("x"))
    trajs = trajectories(args.trials, args.seed)
    spec0 = trajs[0]["spec"]
    perception = make_perception("learned", camera, geometry.trocar, cfg.perception, models_dir=args.models,
                                 T_tool_cam=spec0.T_tool_cam_calib)
    cam = FoveatedRenderCamera(camera, W, H, samples=args.samples, fovea=FoveaConfig())
    reads = PerceptionReads(perception, W, H)
    lc = cfg.perception.learned
    skip = set(FoveaConfig().skip_stages)
    rows: dict[str, list[float]] = {k: [] for k in ("full", "foveated", "coarse", "1spp-denoise", "percept")}
    px, counts = [], {"cycles": 0, "perceived": 0, "reuse0.25": 0, "reuse0.5": 0}
    for tr in trajs:
        spec, T_cam_tool = tr["spec"], np.linalg.inv(tr["spec"].T_tool_cam_true)
        cam.reset()
        n, tips, last_T = 0, 0, None
        for t, stage, T, wants_tip in tr["cycles"][::args.every]:
            counts["cycles"] += args.every
            if stage in skip:
                continue
            counts["perceived"] += args.every
            if last_T is not None:
                mot = image_motion_px(cam.out_camera, last_T, T) * 1280.0 / W
                counts["reuse0.25"] += int(mot <= 0.25 * args.every)
                counts["reuse0.5"] += int(mot <= 0.5 * args.every)
            last_T = T
            p = T[:3, 3]
            tep = cam.out_camera.project(p[None])[0]
            tip = wants_tip and tips < lc.tip_frames and n % lc.tip_every == 0
            tips += int(tip)
            st = {"track": (tep + 0.5) / reads.sd - 0.5, "roi_first": n % lc.tracking_full_every != 0,
                  "lock_mm": float(np.linalg.norm(p)), "tip": tip}
            plan = reads.predict(st, tep, float(np.linalg.norm(p)), cam.fovea.margin_px * cam.scale)
            t0 = time.perf_counter()
            frame, covered = cam.render_plan(plan, T, spec, T_cam_tool, t, n)
            rows["foveated"].append(time.perf_counter() - t0)
            px.append(float(covered.mean()))
            if plan.coarse:
                rows["coarse"].append(rows["foveated"][-1])
            if n % args.denoise_every == 0:
                cam.fovea.window_samples, cam.fovea.window_denoise = 1, True
                t0 = time.perf_counter()
                cam.render_plan(plan, T, spec, T_cam_tool, t, n)
                rows["1spp-denoise"].append(time.perf_counter() - t0)
                cam.fovea.window_samples, cam.fovea.window_denoise = None, False
            if n % args.full_every == 0:
                t0 = time.perf_counter()
                cam.render_frame(T, spec, t, T_cam_tool)
                rows["full"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            perception.process(frame=frame, now=t)
            rows["percept"].append(time.perf_counter() - t0)
            n += 1
    cam.close()
    return frames_report(args, W, H, trajs, rows, px, counts)


def frames_report(args, W, H, trajs, rows, px, counts) -> str:
    ms = {k: 1e3 * float(np.mean(v)) if v else float("nan") for k, v in rows.items()}
    sim_ms = 1e3 * trajs[0]["sim_s_per_cycle"]
    cycles = counts["cycles"] / len(trajs)
    perceived = counts["perceived"] / len(trajs)
    # honest latency (sim.render): a frame only when the perception is free: every ceil(t_p * rate)-th cycle
    rate_every = max(1, int(np.ceil(ms["percept"] * 1e-3 * 30.0 - 1e-9)))

    def per_trial(render_ms, n_frames, n_cycles=cycles):
        return (n_frames * (render_ms + ms["percept"]) + n_cycles * sim_ms) * 1e-3

    lines = [f"### Render side, {W}x{H}, {len(trajs)} trials (seed {args.seed}), Cycles {args.samples} spp; "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {machine()}", "",
             f"Per trial: {cycles:.0f} control cycles, {perceived:.0f} outside the insertion; perception "
             f"{ms['percept']:.0f} ms per frame (the models of `--models`), the simulation {sim_ms:.1f} ms per cycle; "
             f"foveated frames render {100 * np.mean(px):.1f} % of the pixels at full resolution (mean), "
             f"a frame with the coarse pass costs {ms['coarse']:.0f} ms.", "",
             "| setting | render ms / frame | frames / trial | s / trial | trials / 30 min |", "|---|---|---|---|---|"]
    settings = [("whole frame every cycle (before)", ms["full"], cycles),
                ("whole frame, no frames in the insertion", ms["full"], perceived),
                ("foveated, every cycle but the insertion", ms["foveated"], perceived),
                ("foveated + reuse below 0.25 px", ms["foveated"], perceived - counts["reuse0.25"] / len(trajs)),
                ("foveated + reuse below 0.5 px", ms["foveated"], perceived - counts["reuse0.5"] / len(trajs)),
                ("foveated, windows 1 spp + denoised", ms["1spp-denoise"], perceived),
                (f"foveated, frames at the perception's rate (every {rate_every}. cycle: sim.render latency)",
                 ms["foveated"], perceived / rate_every)]
    for name, r, n in settings:
        s = per_trial(r, n)
        lines.append(f"| {name} | {r:.0f} | {n:.0f} | {s:.1f} | {1800.0 / s:.1f} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- loop: closed-loop trials
def loop(args) -> str:
    from colibri_dock.cameras.foveated import FoveaConfig
    from colibri_dock.sim.trial import SimOptions, TrialRunner
    from colibri_dock.sim.world import sample_trial
    from colibri_dock.stack import load_setup

    cfg, camera, geometry, kin, T_tool_cam = load()
    W, H = (int(x) for x in args.size.split("x"))
    lines = [f"### Closed loop, {W}x{H}, trials {args.first}..{args.first + args.trials - 1} (seed {args.seed}), "
             f"models `{args.models}`; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {machine()}", "",
             "| setting | docked | lateral mm (median) | axis deg (median) | TEP error mm (median) | s / trial | "
             "trials / 30 min | frames, reused, retried, whole | full-res pixels | shadow dTEP px / daxis deg (p95) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    setup = load_setup(cfg)
    for name in args.settings.split(","):
        fovea = FoveaConfig(**SETTINGS[name])
        options = SimOptions(perception="render", models_dir=args.models,
                             render_options={"width": W, "height": H, "samples": args.samples, "fovea": fovea})
        runner = TrialRunner(cfg, setup, options)
        shadow = Shadow(runner, args.shadow) if args.shadow and fovea.mode != "full" else None
        res, walls = [], []
        for i in range(args.first, args.first + args.trials):
            spec = sample_trial(cfg.sim, kin, camera, geometry, T_tool_cam, seed=args.seed, index=i)
            t0, sh0 = time.perf_counter(), shadow.seconds if shadow else 0.0
            res.append(runner.run(spec))
            walls.append(time.perf_counter() - t0 - ((shadow.seconds - sh0) if shadow else 0.0))
            print(f"{name} trial {i}: {res[-1].outcome} {res[-1].reason} ({walls[-1]:.0f} s)", flush=True)
        st = runner._render_camera.stats if runner._render_camera is not None else {}
        runner.close()
        lines.append(loop_row(name, res, walls, st, W, H, shadow))
    return "\n".join(lines) + "\n"


def loop_row(name, res, walls, st, W, H, shadow) -> str:
    def med(xs, f=1.0):
        xs = [x * f for x in xs if x is not None]
        return f"{np.median(xs):.3f}" if xs else "-"

    ok = sum(r.success for r in res)
    s = float(np.mean(walls))
    fr = st.get("frames", 0)
    pix = st.get("pixels", 0) / max(1, fr) / (W * H)
    sh = "-"
    if shadow is not None and shadow.d_tep:
        sh = f"{np.percentile(shadow.d_tep, 95):.2f} / {np.percentile(shadow.d_axis, 95):.2f} (n={len(shadow.d_tep)})"
    return (f"| {name} | {ok}/{len(res)} | {med([r.lateral_mm for r in res])} | "
            f"{med([r.axis_err_rad for r in res], 180 / np.pi)} | {med([r.tep_err_mm for r in res])} | {s:.0f} | "
            f"{1800.0 / s:.1f} | {fr}, {st.get('reused', 0)}, {st.get('retries', 0)}, {st.get('full', 0)} | "
            f"{100 * pix:.1f} % | {sh} |")


class Shadow:
    """Every K-th foveated frame also rendered whole and perceived from the same perception state
    (then the state of the foveated run is put back): the foveation's effect on the estimate."""

    def __init__(self, runner, every: int) -> None:
        self.every, self.n, self.seconds = int(every), 0, 0.0   # seconds: its own cost (not the setting's)
        self.d_tep: list[float] = []
        self.d_axis: list[float] = []
        cam = runner._renderer()
        inner = cam.perceive

        def perceive(perception, T_cam_trocar, spec, t, T_cam_tool=None, timestamp=0.0, index=None, stage=None):
            from colibri_dock.cameras.foveated import restore, snapshot

            before = snapshot(perception)
            frame, est = inner(perception, T_cam_trocar, spec, t, T_cam_tool=T_cam_tool, timestamp=timestamp,
                               index=index, stage=stage)
            self.n += frame is not None
            if frame is None or self.n % self.every or not est.found:
                return frame, est
            t0 = time.perf_counter()
            after = snapshot(perception)
            restore(perception, before)
            whole = cam.render_frame(T_cam_trocar, spec, t, T_cam_tool, timestamp=timestamp, index=frame.index)
            ref = perception.process(frame=whole, now=timestamp)
            restore(perception, after)
            self.seconds += time.perf_counter() - t0
            if ref.found:
                self.d_tep.append(float(np.linalg.norm(np.asarray(est.tep_px) - ref.tep_px)))
                c = float(np.clip(np.dot(est.axis_cam, ref.axis_cam), -1.0, 1.0))
                self.d_axis.append(float(np.degrees(np.arccos(c))))
            return frame, est

        cam.perceive = perceive


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("frames", "loop"):
        p = sub.add_parser(name)
        p.add_argument("--models", required=True)
        p.add_argument("--trials", type=int, default=3)
        p.add_argument("--seed", type=int, default=4711)
        p.add_argument("--size", default="1280x720")
        p.add_argument("--samples", type=int, default=2)
        p.add_argument("--out", type=Path, default=None, help="append the table to this markdown file")
    f = sub.choices["frames"]
    f.add_argument("--every", type=int, default=1, help="render every N-th cycle of the trajectories")
    f.add_argument("--full-every", type=int, default=10, help="time a whole frame every N-th frame")
    f.add_argument("--denoise-every", type=int, default=5, help="time 1 spp + denoised windows every N-th frame")
    lp = sub.choices["loop"]
    lp.add_argument("--settings", default="full,foveated")
    lp.add_argument("--first", type=int, default=0)
    lp.add_argument("--shadow", type=int, default=0, help="compare with a whole frame every K-th frame")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    text = frames(args) if args.cmd == "frames" else loop(args)
    print(text)
    if args.out is not None:
        with args.out.open("a", encoding="utf-8") as fh:
            fh.write("\n" + text)


if __name__ == "__main__":
    main()
