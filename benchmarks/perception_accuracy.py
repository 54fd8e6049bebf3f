"""Per-frame accuracy of the whole learned perception (the runtime's own code path) on a dataset.

Each frame goes through ``LearnedPerception`` alone (no tracking, no temporal filter, reset per
frame): the TEP detector (as exported: coarse-to-fine), the axis network, the trocar model fit
seeded by them, and the choice between the two. Against the labels it reports, on frames with a
visible TEP: the detector's TEP error, the final TEP error (the fit's where it holds), median /
mean / PCK@2/5 / failure (> 20 px or missed); on frames without one: the share detected; the axis
error of the network (crop at the detected TEP), of the fit where it holds, and of what the
perception reports. Pixels are those of the dataset's camera.

    python benchmarks/perception_accuracy.py --data data/test720 [--models models] [--json out.json]
        [--label NAME] [--no-fit] [--no-fallback] [--weak-axis] [--max-frames N]
        [--coarse-min-peak P] [--coarse-peaks K]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _summary_px(err: list[float | None]) -> dict:
    e = np.array([np.inf if x is None else x for x in err], float)
    fin = e[np.isfinite(e)]
    return {"n": int(len(e)), "median_px": float(np.median(e)) if len(e) else None,
            "mean_px": float(np.mean(fin[fin <= 20])) if np.any(fin <= 20) else None,
            "pck2": float(np.mean(e <= 2)), "pck5": float(np.mean(e <= 5)),
            "failure": float(np.mean(e > 20))}


def _summary_deg(err: list[float]) -> dict:
    e = np.array(err, float)
    if not len(e):
        return {"n": 0}
    return {"n": int(len(e)), "median_deg": float(np.median(e)), "mean_deg": float(np.mean(e)),
            "p90_deg": float(np.percentile(e, 90)), "under5": float(np.mean(e < 5)),
            "under10": float(np.mean(e < 10)), "under15": float(np.mean(e < 15))}


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1))))


def evaluate(data: Path, models: Path | None, use_fit: bool, max_frames: int | None, threads: int = 2,
             fallback: bool | None = None, weak_axis: bool = False, coarse_min_peak: float | None = None,
             coarse_peaks: int = 1, pose_precision: str = "auto") -> dict:
    from colibri_core.camera import CameraModel
    from colibri_core.dataset import read_labels, read_rgb
    from colibri_core.schemas import load_trocar_config
    from colibri_dock.cameras.base import Frame
    from colibri_dock.config import LearnedPerceptionConfig
    from colibri_dock.perception.learned import LearnedPerception

    meta = json.loads((data / "dataset.json").read_text())
    camera = CameraModel.from_dict(meta["camera"])
    trocar = load_trocar_config().trocar
    cfg = LearnedPerceptionConfig(models_dir=str(models) if models else None, filter_frames=1, tracking=False,
                                  measure_tip=False, hub_every=1, min_confidence=0.3,
                                  fit={"enabled": use_fit, "weak_axis": weak_axis}, whole_frame_fallback=fallback,
                                  coarse_min_peak=coarse_min_peak, coarse_peaks=coarse_peaks,
                                  pose_precision=pose_precision)
    p = LearnedPerception.from_config(camera, trocar, cfg)
    labels = read_labels(data)[: max_frames or None]
    det_err, fin_err, fp, out_ax, times = [], [], [], [], []
    net_ax, fit_ax, weak_ax, fit_ok, fit_weak = [], [], [], [], []
    for i, lab in enumerate(labels):
        rgb = read_rgb(data / lab.files["image"])
        p.reset()
        t0 = time.perf_counter()
        est = p.process(frame=Frame(rgb, 0.0, i), now=0.0)
        times.append(time.perf_counter() - t0)
        if not lab.tep_visible:
            fp.append(bool(est.found))
            continue
        gt = np.asarray(lab.tep_px, float)
        if not est.found:
            det_err.append(None)
            fin_err.append(None)
            continue
        axis_gt = np.asarray(lab.axis_cam, float)
        fin_err.append(float(np.linalg.norm(est.tep_px - gt)))
        d = est.extra.get("detector_tep_px")
        det_err.append(float(np.linalg.norm(np.asarray(d) - gt)) if d is not None else fin_err[-1])
        out_ax.append(_angle_deg(est.axis_cam, axis_gt))
        if est.extra.get("net_axis_cam") is not None:
            net_ax.append(_angle_deg(est.extra["net_axis_cam"], axis_gt))
        ok, weak = est.extra.get("axis_source") == "fit", est.extra.get("axis_source") == "fit_weak"
        fit_ok.append(ok)
        fit_weak.append(weak)
        if ok:
            fit_ax.append(out_ax[-1])
        if weak:
            weak_ax.append(out_ax[-1])
    return {"data": str(data), "models": str(models or "shipped"), "fit": use_fit, "frames": len(labels),
            "tep_detector": _summary_px(det_err), "tep_final": _summary_px(fin_err),
            "no_tep_frames": len(fp), "no_tep_detected": float(np.mean(fp)) if fp else None,
            "axis_net": _summary_deg(net_ax), "axis_fit": _summary_deg(fit_ax), "axis_fit_weak": _summary_deg(weak_ax),
            "axis_out": _summary_deg(out_ax), "fit_share": float(np.mean(fit_ok)) if fit_ok else None,
            "fit_weak_share": float(np.mean(fit_weak)) if fit_weak else None, "weak_axis": weak_axis,
            "ms_per_frame_median": 1000 * float(np.median(times))}


def _table(r: dict) -> str:
    """A short markdown summary of :func:`evaluate`'s result."""
    def px(s: dict) -> str:
        if not s.get("n") or s.get("median_px") is None:
            return "| - | - | - | - |"
        return (f"| {s['median_px']:.2f} | {100 * s['pck2']:.1f} % | {100 * s['pck5']:.1f} % "
                f"| {100 * s['failure']:.1f} % |")

    def deg(s: dict) -> str:
        if not s.get("n"):
            return "| 0 | - | - | - |"
        return f"| {s['n']} | {s['median_deg']:.2f} | {100 * s['under5']:.1f} % | {100 * s['under10']:.1f} % |"

    neg = "-" if r["no_tep_detected"] is None else f"{100 * r['no_tep_detected']:.1f} % of {r['no_tep_frames']}"
    fit = "-" if r["fit_share"] is None else f"{100 * r['fit_share']:.0f} %"
    weak = "-" if r.get("fit_weak_share") is None else f"{100 * r['fit_weak_share']:.0f} %"
    return "\n".join([
        f"{r['label'] or r['data']}: {r['frames']} frames, models {r['models']}, "
        f"{r['ms_per_frame_median']:.0f} ms per frame (median)",
        "| TEP | median px | PCK@2 | PCK@5 | failure |", "|---|---|---|---|---|",
        "| detector " + px(r["tep_detector"]), "| reported " + px(r["tep_final"]),
        f"detections on frames without a visible TEP: {neg}; the fit decided the axis on {fit} of the found TEPs, "
        f"a weak fit (refused on the tilt's evidence) gave it on {weak}",
        "| axis | n | median deg | < 5 deg | < 10 deg |", "|---|---|---|---|---|",
        "| network " + deg(r["axis_net"]), "| fit (where accepted) " + deg(r["axis_fit"]),
        "| weak fit (where it gave the axis) " + deg(r.get("axis_fit_weak", {})),
        "| reported " + deg(r["axis_out"])])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--models", type=Path, default=None, help="models folder (default: the shipped models/)")
    ap.add_argument("--no-fit", action="store_true", help="the networks alone (no model fit)")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--no-fallback", action="store_true",
                    help="no whole-frame detector pass (the rig config's default); default: as exported")
    ap.add_argument("--weak-axis", action="store_true",
                    help="a fit refused on the tilt's evidence alone gives the axis (fit.weak_axis; default off)")
    ap.add_argument("--coarse-min-peak", type=float, default=None,
                    help="the coarse pass's peak threshold (perception.learned.coarse_min_peak; default: as exported)")
    ap.add_argument("--coarse-peaks", type=int, default=1,
                    help="windows at up to this many coarse maxima (perception.learned.coarse_peaks; default 1)")
    ap.add_argument("--pose-precision", choices=("auto", "int8", "fp"), default="auto",
                    help="the axis regressor's file (perception.learned.pose_precision; auto: int8 where shipped)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--label", default="")
    a = ap.parse_args()
    r = evaluate(a.data, a.models, not a.no_fit, a.max_frames, fallback=False if a.no_fallback else None,
                 weak_axis=a.weak_axis, coarse_min_peak=a.coarse_min_peak, coarse_peaks=a.coarse_peaks,
                 pose_precision=a.pose_precision)
    r["pose_precision"] = a.pose_precision
    r["whole_frame_fallback"] = "off" if a.no_fallback else "as exported"
    r["coarse_min_peak"] = a.coarse_min_peak
    r["coarse_peaks"] = a.coarse_peaks
    r["label"] = a.label
    print(_table(r))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()
