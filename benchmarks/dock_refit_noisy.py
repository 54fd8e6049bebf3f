"""Re-fit the noisy perception to what the learned perception did in render-in-the-loop trials
(issue 14.4): read the per-trial logs of `colibri-dock sim --perception render --log-dir DIR`,
compare every estimate with the simulator's truth at its capture pose, and print the measured
error model as a `perception.noisy` overlay (YAML) with the figures behind each value.

    .venv/bin/python benchmarks/dock_refit_noisy.py --logs DIR [--yaml OUT.yaml] [--json OUT.json]

Per estimate: the TEP pixel error (the true TEP projected with the trial's true hand-eye at the
capture joints), the axis error (camera frame), the hub size relative to the exact projection;
misses split into "hidden" (the instrument tip's pixel within `--hidden-px` of the TEP's: the noisy model's
`instrument_hides_px`) and the rest (`dropout_prob`). The axis error is split into a per-trial
mean rotation (`axis_bias_sigma_rad`) and the scatter around it (`axis_sigma_rad`), the hub's
likewise (`hub_bias_rel_mean` and `hub_bias_rel_sigma` over trials, `hub_rel_sigma`). Latency and
rate come from the render loop's config (`sim.render.latency_s`), not from the logs. The JSON also
has the passed pre-insertion gates' hub-minus-ray depths (`gate_hub_minus_ray_mm`, per trial in
`gate_per_trial`): a hub size bias shows there as a shift of the hub depth against the rays.
Per axis source (`axis_by_source`: the network, the trocar-model fit) the per-frame axis error, and
per trial the planner's axis window when the insertion began (`axis_window`: the robust mean of the
last `--axis-window` axes in the base frame, restarted by a retreat, vs that of the fitted ones
alone where there are `--axis-fit-min`; `planner.axis_fit_min`), against the truth.
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np


def _trial_truth(header: dict, cfg, camera, geometry, kin, T_tool_cam):
    from colibri_dock.sim.world import sample_trial

    t = header["trial"]
    return sample_trial(cfg.sim, kin, camera, geometry, T_tool_cam, seed=int(t["seed"]), index=int(t["index"]))


@functools.cache
def _setup_of(config_json: str):
    from colibri_core.config import config_from_dict
    from colibri_core.kinematics import Kinematics
    from colibri_dock.config import DockConfig
    from colibri_dock.sim.trial import load_sim_setup

    cfg = config_from_dict(json.loads(config_json), DockConfig, source="the trial log's header config")
    camera, geometry, robot_cfg, T_tool_cam = load_sim_setup(cfg)
    return cfg, camera, geometry, Kinematics(robot_cfg), T_tool_cam


def _log_setup(header: dict):
    """The run's config, camera, trocar, kinematics and nominal hand-eye, from the log's header (its
    camera file: the truth is projected with the intrinsics the trial was rendered with)."""
    return _setup_of(json.dumps(header.get("config") or {}, sort_keys=True))


def _frames(path: Path):
    """(header, {capture time: cycle row}, [cycle rows with a new estimate]).

    An estimate is stamped with its frame's capture time (``estimate.t``), the ``now`` of the
    cycle that took the frame: that row's joints are the capture pose. (A row's ``frame`` is the
    count of frames taken so far, one more than the index of the frame it took: matching on it
    put the truth one cycle early, a TEP error of one cycle's image motion on moving frames.)"""
    header, by_time, with_est, seen = None, {}, [], set()
    for line in path.open():
        row = json.loads(line)
        if row.get("type") == "header":
            header = row
        elif row.get("type") == "cycle":
            by_time.setdefault(_time_key(row["now"]), row)
            est = row.get("estimate")
            if est and est.get("frame") is not None and est["frame"] not in seen:
                seen.add(est["frame"])
                with_est.append(row)
    return header, by_time, with_est


def _time_key(t: float) -> int:
    """A capture time as a dictionary key (microseconds: the logged floats of one time agree)."""
    return round(float(t) * 1e6)


def _gate_depths(path: Path) -> list[dict]:
    """The passed pre-insertion gates of a trial log: the hub depth minus the ray depth along the
    newest ray and both stds (a hub size bias shows as a shift of the hub against the rays)."""
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        rec = json.loads(line)
        if rec.get("type") == "end":
            for ev in ((rec.get("result") or {}).get("gate") or {}).get("events", []):
                if ev.get("ok") and ev.get("hub_minus_ray_mm") is not None:
                    rows.append({k: ev[k] for k in ("t", "hub_minus_ray_mm", "ray_depth_std_mm", "hub_depth_std_mm")})
    return rows


def _window_errors(window: list[tuple[str, np.ndarray, np.ndarray]], fit_min: int) -> dict:
    """The axis window's robust mean (base frame) vs the truth of its newest frame, deg: of all
    its axes, and of the fitted ones alone (None with fewer than ``fit_min``)."""
    from colibri_core.rotations import angle_between_axes, robust_axis_mean

    def err(axes: list[np.ndarray]) -> float:
        A = np.stack(axes)
        mean = robust_axis_mean(A)[0] if len(A) >= 3 else A.mean(axis=0)
        return float(np.degrees(angle_between_axes(mean, window[-1][2])))

    fitted = [a for src, a, _ in window if src == "fit"]
    return {"n": len(window), "fitted": len(fitted), "all_deg": err([a for _, a, _ in window]),
            "fit_only_deg": err(fitted) if fitted and len(fitted) >= max(1, fit_min) else None}


def _insertion_window(rows: list[dict], by_time: dict, spec, kin, size: int, fit_min: int) -> dict | None:
    """The planner's axis window when the insertion began: the last ``size`` found estimates captured
    since the last retreat (which restarts it), as (source, axis, true axis) in the base frame."""
    window: list[tuple[str, np.ndarray, np.ndarray]] = []
    for row in rows:
        if row.get("stage") == "insert":
            break
        if row.get("stage") == "retreat":
            window.clear()
        est = row["estimate"]
        cap = by_time.get(_time_key(est["t"]))
        if not est.get("found") or est.get("axis_cam") is None or cap is None or "truth" not in cap:
            continue
        R_base_cam = (kin.forward(np.asarray(cap["q"], float)) @ spec.T_tool_cam_true)[:3, :3]
        window.append((str(est.get("axis_source", "unknown")), R_base_cam @ np.asarray(est["axis_cam"], float),
                       np.asarray(cap["truth"]["axis_base"], float)))
        del window[:-size]
    return _window_errors(window, fit_min) if window else None


def measure(log_dir: Path, hidden_px: float, axis_window: int = 30, axis_fit_min: int = 2) -> dict:
    from colibri_core.transforms import invert_T
    from colibri_dock.perception.geometry import hub_major_px

    px_err, misses, hidden, n_frames, trials = [], 0, 0, 0, []
    for path in sorted(log_dir.glob("trial_*.jsonl")):
        header, by_time, rows = _frames(path)
        cfg, camera, geometry, kin, T_tool_cam = _log_setup(header)
        spec = _trial_truth(header, cfg, camera, geometry, kin, T_tool_cam)
        axes, hubs, sources = [], [], []
        for row in rows:
            est = row["estimate"]
            cap = by_time.get(_time_key(est["t"]))
            if cap is None or "truth" not in cap:
                continue
            n_frames += 1
            T_base_cam = kin.forward(np.asarray(cap["q"], float)) @ spec.T_tool_cam_true
            T_cam_base = invert_T(T_base_cam)
            tep_cam = (T_cam_base @ np.r_[cap["truth"]["tep_base"], 1.0])[:3]
            axis_cam = T_cam_base[:3, :3] @ np.asarray(cap["truth"]["axis_base"], float)
            tip_cam = invert_T(spec.T_tool_cam_true)[:3, 3]
            if not est.get("found"):
                near = np.linalg.norm(camera.project(tip_cam[None])[0] - camera.project(tep_cam[None])[0]) < hidden_px
                hidden += int(near)
                misses += int(not near)
                continue
            px_err.append(np.asarray(est["tep_px"], float) - camera.project(tep_cam[None])[0])
            a = np.asarray(est["axis_cam"], float)
            axes.append((a / np.linalg.norm(a), axis_cam))
            sources.append(str(est.get("axis_source", "unknown")))
            if est.get("hub_major_px"):
                true_major = hub_major_px(camera, tep_cam, axis_cam, geometry.trocar.hub_diameter_mm)
                hubs.append(est["hub_major_px"] / true_major)
        trials.append({"index": header["trial"]["index"], "axes": axes, "sources": sources, "hubs": hubs,
                       "gate": _gate_depths(path),
                       "window": _insertion_window(rows, by_time, spec, kin, axis_window, axis_fit_min)})
    return _summarize(np.asarray(px_err).reshape(-1, 2), misses, hidden, n_frames, trials)


def _axis_split(trials: list[dict], fitted: bool | None = None) -> tuple[float, float, list[float]]:
    """Per-trial mean axis error (tangent components, rad) and the scatter around it: of every
    axis (``fitted`` None), of the trocar-model fit's alone (True) or of the others (False)."""
    from colibri_core.rotations import perpendicular_basis

    biases, scatter, angles = [], [], []
    for t in trials:
        axes = [a for a, src in zip(t["axes"], t["sources"], strict=True)
                if fitted is None or (src == "fit") == fitted]
        if len(axes) < 3:
            continue
        d = []
        for est, true in axes:
            e1, e2 = perpendicular_basis(true / np.linalg.norm(true))
            d.append([est @ e1, est @ e2])
            angles.append(float(np.degrees(np.arccos(np.clip(est @ true, -1, 1)))))
        d = np.asarray(d)
        biases.append(d.mean(axis=0))
        scatter.append(d - d.mean(axis=0))
    b = np.asarray(biases)
    s = np.concatenate(scatter) if scatter else np.zeros((0, 2))
    return _rms(b), _rms(s), angles


def _axis_sources(trials: list[dict]) -> dict:
    """Per-frame axis error per source, and the insertion windows' errors (all axes / fitted alone)."""
    from colibri_core.rotations import angle_between_axes

    by_source: dict[str, list[float]] = {}
    for t in trials:
        for (est, true), src in zip(t["axes"], t["sources"], strict=True):
            by_source.setdefault(src, []).append(float(np.degrees(angle_between_axes(est, true))))
    windows = {t["index"]: t["window"] for t in trials if t.get("window")}
    fit_only = [w["fit_only_deg"] for w in windows.values() if w["fit_only_deg"] is not None]
    # the planner's choice (planner.axis_fit_min): the fitted axes' mean where there are enough, else all
    chosen = [w["all_deg"] if w["fit_only_deg"] is None else w["fit_only_deg"] for w in windows.values()]
    return {"axis_by_source": {k: _quantiles(v) for k, v in sorted(by_source.items())},
            "axis_window": {"all": _quantiles([w["all_deg"] for w in windows.values()]),
                            "fit_only": _quantiles(fit_only), "fit_only_else_all": _quantiles(chosen),
                            "per_trial": windows}}


def _quantiles(x: list[float]) -> dict:
    """n, median, 10th / 90th / 95th percentile, max (None without values)."""
    if not x:
        return {"n": 0, "median": None, "p10": None, "p90": None, "p95": None, "max": None}
    return {"n": len(x), "median": float(np.median(x)), "p10": float(np.percentile(x, 10)),
            "p90": float(np.percentile(x, 90)), "p95": float(np.percentile(x, 95)), "max": float(np.max(x))}


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x ** 2))) if len(x) else 0.0


def _summarize(px: np.ndarray, misses: int, hidden: int, n_frames: int, trials: list[dict]) -> dict:
    r = np.linalg.norm(px, axis=1)
    inl = px[r <= 20.0]
    mad = 1.4826 * np.median(np.abs(inl - np.median(inl, axis=0)), axis=0) if len(inl) else np.zeros(2)
    n_fit = sum(src == "fit" for t in trials for src in t["sources"])
    # with the fit's axes in the logs the model has both sources (perception.noisy.fit_axis_*)
    bias_rad, frame_rad, angles = _axis_split(trials, False if n_fit else None)
    fit_bias_rad, fit_frame_rad, fit_angles = _axis_split(trials, True)
    hub_bias = [np.mean(t["hubs"]) - 1.0 for t in trials if len(t["hubs"]) >= 3]
    hub_frame = np.concatenate([np.asarray(t["hubs"]) - np.mean(t["hubs"]) for t in trials if len(t["hubs"]) >= 3]) \
        if hub_bias else np.zeros(0)
    found = len(r)
    seen = n_frames - hidden
    return {
        "frames": n_frames, "found": found, "hidden_by_instrument": hidden, "missed_otherwise": misses,
        "tep_px_median": float(np.median(r)) if found else None,
        "tep_sigma_px": float(np.mean(mad)), "outlier_prob": float(np.mean(r > 20.0)) if found else 0.0,
        "dropout_prob": misses / seen if seen else 0.0,
        "axis_deg_median": float(np.median(angles)) if angles else None,
        "axis_bias_sigma_rad": bias_rad, "axis_sigma_rad": frame_rad,
        "fit_axis_prob": n_fit / found if found else 0.0,
        "fit_axis_deg_median": float(np.median(fit_angles)) if fit_angles else None,
        "fit_axis_bias_sigma_rad": fit_bias_rad, "fit_axis_sigma_rad": fit_frame_rad,
        "hub_frames": int(sum(len(t["hubs"]) for t in trials)),
        "hub_bias_rel_sigma": float(np.std(hub_bias)) if hub_bias else 0.0,   # around the mean below
        "hub_bias_rel_mean": float(np.mean(hub_bias)) if hub_bias else 0.0,
        "hub_rel_sigma": float(np.std(hub_frame)) if len(hub_frame) else 0.0,
        "gate_hub_minus_ray_mm": _quantiles([g["hub_minus_ray_mm"] for t in trials for g in t["gate"]]),
        "gate_per_trial": {t["index"]: t["gate"] for t in trials if t["gate"]},
        **_axis_sources(trials),
        "trials": len(trials),
    }


def to_yaml(m: dict, latency_s: float, hidden_px: float) -> str:
    lines = ["# perception.noisy re-fitted by benchmarks/dock_refit_noisy.py from "
             f"{m['trials']} render trials ({m['frames']} estimates)", "perception:", "  noisy:"]
    vals = [("tep_sigma_px", m["tep_sigma_px"], f"robust std per axis; median error {m['tep_px_median']:.2f} px"),
            ("outlier_prob", m["outlier_prob"], "found > 20 px off"),
            ("dropout_prob", m["dropout_prob"], f"{m['missed_otherwise']} misses not hidden by the instrument"),
            ("axis_sigma_rad", m["axis_sigma_rad"], "per frame, around the trial's mean"),
            ("axis_bias_sigma_rad", m["axis_bias_sigma_rad"],
             f"per trial; median error {m['axis_deg_median']:.2f} deg"),
            ("axis_outlier_prob", 0.0, "in the scatter above"),
            ("fit_axis_prob", m["fit_axis_prob"], "found frames with the trocar-model fit's axis"),
            ("fit_axis_sigma_rad", m["fit_axis_sigma_rad"], "its scatter per frame"),
            ("fit_axis_bias_sigma_rad", m["fit_axis_bias_sigma_rad"],
             f"... per trial; median error {m['fit_axis_deg_median'] or 0:.2f} deg"),
            ("hub_rel_sigma", m["hub_rel_sigma"], f"{m['hub_frames']} hub sizes"),
            ("hub_bias_rel_sigma", m["hub_bias_rel_sigma"], "per trial, around the mean"),
            ("hub_bias_rel_mean", m["hub_bias_rel_mean"], "mean over trials (perception.learned.hub_scale "
             f"{1.0 / (1.0 + m['hub_bias_rel_mean']):.4f} of today's removes it)"),
            ("hub_sigma_px", 0.0, "in the relative terms"),
            ("latency_s", latency_s, "sim.render.latency_s"), ("latency_jitter_s", 0.0, "fixed in the render loop"),
            ("rate_hz", 1.0 / latency_s, "one estimate per latency"),
            ("instrument_hides_px", hidden_px, f"{m['hidden_by_instrument']} estimates hidden")]
    lines += [f"    {k}: {v:.4g}   # {why}" for k, v, why in vals]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=Path, required=True)
    ap.add_argument("--hidden-px", type=float, default=8.0)
    ap.add_argument("--axis-window", type=int, default=30, help="the planner's axis window (planner.axis_window)")
    ap.add_argument("--axis-fit-min", type=int, default=2, help="fitted axes for a fit-only window mean")
    ap.add_argument("--yaml", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from colibri_dock.config import DockConfig

    m = measure(args.logs, args.hidden_px, args.axis_window, args.axis_fit_min)
    latency = DockConfig().sim.render.latency_s or 0.1
    text = to_yaml(m, latency, args.hidden_px)
    print(json.dumps(m, indent=1))
    print(text)
    if args.yaml:
        args.yaml.write_text(text)
    if args.json:
        args.json.write_text(json.dumps(m, indent=1))


if __name__ == "__main__":
    main()
