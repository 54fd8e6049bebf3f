"""The learned perception frame by frame at the poses of render-in-the-loop trials (issues 13 / 14).

A render trial's log says where the camera was, but not what it saw. ``render`` re-renders still,
full frames at logged capture poses (the trial's own look from its config's ``sim.render.look``,
the camera file's depth of field, the instrument in view; no motion blur, the whole frame rendered:
not the loop's foveated frames); ``eval`` runs every frame through ``LearnedPerception`` cold (reset
per frame: the coarse pass, no tracking, as at the acquisition or after a loss) and reports, against
the truth: found / missed (and whether the instrument's tip covered the TEP), the TEP error, the axis
network's and the trocar-model fit's errors, the fit's acceptance by the depth of field's blur at the
TEP, why the fit or the hub fit refused. ``--set KEY=VALUE`` overrides the docking config (YAML
values), e.g. ``perception.learned.coarse_peaks=3``, so settings can be screened on the same frames.

    .venv/bin/python benchmarks/dock_loop_frames.py render --logs DIR --out FRAMES.npz [--per-trial 4]
    .venv/bin/python benchmarks/dock_loop_frames.py eval --frames FRAMES.npz [--set K=V ...] [--json OUT]
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dock_refit_noisy import _frames, _log_setup, _time_key, _trial_truth  # noqa: E402  (the log readers)

STAGES = ("acquire", "align_axis", "align_xy", "approach")
BLUR_BINS = ((0.0, 4.0), (4.0, 7.0), (7.0, 10.0), (10.0, np.inf))


def _picks(rows: list[dict], per_trial: int) -> list[dict]:
    """``per_trial`` cycles with a new estimate, spread evenly over the motion stages' cycles."""
    cand = [r for r in rows if r.get("stage") in STAGES]
    if not cand:
        return []
    return [cand[int(i)] for i in np.unique(np.linspace(0, len(cand) - 1, per_trial).round().astype(int))]


def render(logs: Path, out: Path, per_trial: int, samples: int, size: tuple[int, int] | None = None) -> int:
    """Render the frames (``size``: (W, H), default the camera file's); returns how many."""
    from colibri_core.transforms import invert_T
    from colibri_dock.cameras.render_camera import RenderCamera
    from colibri_dock.sim.trial import _load_look, render_optics
    from colibri_gen.sampling import sample_look

    frames, meta, cam, look = [], [], None, None
    for path in sorted(logs.glob("trial_*.jsonl")):
        header, by_time, rows = _frames(path)
        cfg, camera, geometry, kin, T_tool_cam = _log_setup(header)
        spec = _trial_truth(header, cfg, camera, geometry, kin, T_tool_cam)
        if cam is None:
            look = _load_look(cfg.sim.render.look)
            kw = {} if look is None else {"gen_cfg": look[0], "backgrounds": look[1]}
            w, h = size or (None, None)
            cam = RenderCamera(camera, width=w, height=h, samples=samples, **kw)
            if cfg.sim.render.depth_of_field:
                cam.set_optics(render_optics(cfg, "render"))
        cam.set_look(None if look is None else sample_look(look[0], spec.seed, spec.index, len(look[1])))
        T_cam_tool = invert_T(spec.T_tool_cam_true)
        for row in _picks(rows, per_trial):
            cap = by_time.get(_time_key(row["estimate"]["t"]))
            if cap is None:
                continue
            T_cam_trocar = invert_T(kin.forward(np.asarray(cap["q"], float)) @ spec.T_tool_cam_true) @ \
                spec.T_base_trocar(cap["t"])
            frames.append(cam.render_frame(T_cam_trocar, spec, cap["t"], T_cam_tool=T_cam_tool, index=len(frames)).rgb)
            meta.append({"log": path.name, "trial": spec.index, "stage": cap["stage"],
                         "T_cam_trocar": T_cam_trocar.tolist(), "T_cam_tool": T_cam_tool.tolist(),
                         "T_tool_cam_calib": np.asarray(spec.T_tool_cam_calib).tolist(),
                         "config": header.get("config")})
        print(f"{path.name}: {len(frames)} frames", flush=True)
    if not frames:
        raise SystemExit(f"error: {logs}: no trial log with estimates in the motion stages")
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, rgb=np.stack(frames), meta=json.dumps(meta))
    return len(frames)


def _overrides(pairs: list[str]) -> dict:
    """``--set KEY=VALUE`` items as a nested dict (the training CLIs' parser); one line when malformed."""
    from colibri_core.config import parse_sets

    try:
        return parse_sets(pairs)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None


def _frame_row(per, camera, optics, img: np.ndarray, m: dict, i: int) -> dict:
    """One cold frame through the perception vs its truth."""
    from colibri_core.rotations import angle_between_axes
    from colibri_dock.cameras.base import Frame
    from colibri_dock.perception.geometry import hub_depth

    T, T_tool = np.asarray(m["T_cam_trocar"]), np.asarray(m["T_cam_tool"])
    tep_cam, axis_cam = T[:3, 3], T[:3, 2]
    per.reset()
    est = per.process(Frame(rgb=img, timestamp=0.0, index=i))
    tep_px = camera.project(tep_cam[None])[0]
    tip_px = camera.project(T_tool[:3, 3][None])[0]
    row = {"i": i, "trial": m["trial"], "stage": m["stage"], "depth_mm": float(tep_cam[2]),
           "blur_px": float(optics.blur_px(camera, tep_cam[2])) if optics is not None else 0.0,
           "tip_tep_px": float(np.linalg.norm(tip_px - tep_px)), "found": bool(est.found)}
    if not est.found:
        return row

    def deg(a) -> float | None:
        return None if a is None else float(np.degrees(angle_between_axes(np.asarray(a) / np.linalg.norm(a), axis_cam)))

    ex = est.extra or {}
    fit = ex.get("fit") or {}
    # the reported hub size as the planner's depth (along the TEP ray) minus the true distance; the true
    # axis converts it, so this is the size's own error
    hub_err = None if est.hub_major_px is None else float(
        hub_depth(camera, est.tep_px, axis_cam, est.hub_major_px, per.trocar.hub_diameter_mm) - np.linalg.norm(tep_cam))
    row.update(tep_err_px=float(np.linalg.norm(np.asarray(est.tep_px) - tep_px)), source=ex.get("axis_source"),
               net_deg=deg(ex.get("net_axis_cam")), reported_deg=deg(est.axis_cam),
               fit_reason=fit.get("reason", "no fit run") if fit else "no fit run",
               hub_refused=ex.get("hub_refused") or "", hub_depth_err_mm=hub_err)
    return row


def evaluate(frames: Path, config: str | None, sets: list[str]) -> dict:
    from colibri_core.camera import read_camera_optics
    from colibri_core.config import config_from_dict, deep_update, default_config_path
    from colibri_dock.config import DockConfig, load_dock_config
    from colibri_dock.perception import make_perception
    from colibri_dock.sim.trial import load_sim_setup

    data = np.load(frames)
    rgb, meta = data["rgb"], json.loads(str(data["meta"]))
    over = _overrides(sets)
    if config is not None:
        cfg = load_dock_config(config, over or None)
    else:   # the logged run's config, with the overrides
        cfg = config_from_dict(deep_update(meta[0]["config"], over), DockConfig, source=f"{frames}: the run's config")
    camera, geometry, _, _ = load_sim_setup(cfg)
    optics = read_camera_optics(cfg.files.camera or default_config_path("camera.yaml")) \
        if cfg.sim.render.depth_of_field else None
    T_tool_cam = np.asarray(meta[0]["T_tool_cam_calib"])   # the trials' calibrated hand-eye: the tip window
    per = make_perception("learned", camera, geometry.trocar, cfg.perception, T_tool_cam=T_tool_cam, optics=optics)
    rows = [_frame_row(per, camera, optics, img, m, i) for i, (img, m) in enumerate(zip(rgb, meta, strict=True))]
    return {"frames": str(frames), "overrides": over, "summary": summarize(rows), "rows": rows}


def summarize(rows: list[dict]) -> dict:
    found = [r for r in rows if r["found"]]
    hidden = sum(1 for r in rows if not r["found"] and r["tip_tep_px"] < 30.0)
    out = {"frames": len(rows), "found": len(found), "missed_tip_over_tep": hidden,
           "missed_otherwise": len(rows) - len(found) - hidden,
           "wrong_place": sum(1 for r in found if r["tep_err_px"] > 20.0),
           "fit_accepted": sum(1 for r in found if r["source"] == "fit"), "by_blur": []}
    for lo, hi in BLUR_BINS:
        b = [r for r in found if lo <= r["blur_px"] < hi]
        fit = [r["reported_deg"] for r in b if r["source"] == "fit"]
        net = [r["net_deg"] for r in b if r["net_deg"] is not None]
        out["by_blur"].append({"blur_px": [lo, hi], "found": len(b), "fit_accepted": len(fit),
                               "fit_median_deg": float(np.median(fit)) if fit else None,
                               "net_median_deg": float(np.median(net)) if net else None})
    hub = np.array([r["hub_depth_err_mm"] for r in found if r.get("hub_depth_err_mm") is not None])
    out["hub"] = {"measured": len(hub), "median_abs_err_mm": float(np.median(np.abs(hub))) if len(hub) else None,
                  "median_err_mm": float(np.median(hub)) if len(hub) else None,
                  "over_1mm": int(np.sum(np.abs(hub) > 1.0))}
    out["fit_reasons"] = collections.Counter(r["fit_reason"].split(" (")[0] or "accepted" for r in found).most_common()
    out["hub_refused"] = collections.Counter(r["hub_refused"].split(" (")[0] or "-" for r in found).most_common()
    return out


def _print(summary: dict) -> None:
    s = summary
    print(f"frames {s['frames']}: found {s['found']} (at a wrong place > 20 px: {s['wrong_place']}), missed "
          f"{s['missed_tip_over_tep']} with the tip over the TEP + {s['missed_otherwise']} otherwise; "
          f"the fit accepted on {s['fit_accepted']}")
    print("| blur at the TEP (px) | found | fit accepted | fit axis median deg | network axis median deg |")
    print("|---|---|---|---|---|")
    for b in s["by_blur"]:
        f = "-" if b["fit_median_deg"] is None else f"{b['fit_median_deg']:.2f}"
        n = "-" if b["net_median_deg"] is None else f"{b['net_median_deg']:.2f}"
        print(f"| {b['blur_px'][0]:g}-{b['blur_px'][1]:g} | {b['found']} | {b['fit_accepted']} | {f} | {n} |")
    h = s["hub"]
    if h["measured"]:
        print(f"hub sizes {h['measured']}: their depth {h['median_err_mm']:+.2f} mm (median), |error| median "
              f"{h['median_abs_err_mm']:.2f} mm, {h['over_1mm']} over 1 mm")
    print("fit verdicts:", s["fit_reasons"])
    print("hub fit refusals:", s["hub_refused"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="still frames at the logged capture poses")
    r.add_argument("--logs", type=Path, required=True, help="--log-dir of a colibri-dock sim --perception render run")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--per-trial", type=int, default=4)
    r.add_argument("--samples", type=int, default=2)
    r.add_argument("--size", default=None, help="WxH (default: the camera file's size)")
    e = sub.add_parser("eval", help="every frame through the learned perception, cold")
    e.add_argument("--frames", type=Path, required=True)
    e.add_argument("--config", default=None, help="docking config (default: the logged run's)")
    e.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    e.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if args.cmd == "render":
        if not args.logs.is_dir():
            raise SystemExit(f"error: {args.logs}: not a folder of trial logs")
        try:
            for path in sorted(args.logs.glob("trial_*.jsonl")):
                _frames(path)   # every log readable before any render
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise SystemExit(f"error: {path}: not a colibri-dock sim trial log ({exc})") from None
        size = None
        if args.size:
            try:
                size = tuple(int(x) for x in args.size.lower().split("x"))
                assert len(size) == 2 and min(size) > 0
            except (ValueError, AssertionError):
                raise SystemExit(f"error: --size {args.size!r}: expected WxH, e.g. 1280x720") from None
        print(f"{render(args.logs, args.out, args.per_trial, args.samples, size)} frames -> {args.out}")
        return
    if not args.frames.is_file():
        raise SystemExit(f"error: {args.frames}: no such frames file (make it with `render`)")
    from colibri_core.config import ConfigError

    try:
        res = evaluate(args.frames, args.config, args.sets)
    except ConfigError as exc:
        raise SystemExit(f"error: {exc}") from None
    _print(res["summary"])
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
