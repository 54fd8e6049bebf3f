"""Why the runtime's detector misses a cold frame (issue 13): the coarse pass or the fine window?

Each frame goes through the shipped detector as the runtime's CPU config runs it (coarse-to-fine,
no whole-frame fallback, ``--coarse-min-peak``). For every frame it misses, the shrunk frame's
heatmap is searched for its local maxima at or above ``--floor`` (the detector's ``coarse_maxima``,
over 11 coarse pixels), strongest first, and the full-resolution window is run at each in turn until one detects
(at most ``--peaks``): what a "next peaks" fallback would find, and what it would get wrong. Per
window it records the coarse peak, its distance to the labelled TEP, the fine heatmap's maximum
and where that lies.

    python benchmarks/tep_miss_anatomy.py --data data/test720 [--models DIR] [--json out.json]

(results/perception/miss_anatomy_*.json were written with an equivalent scipy maximum filter, before
the detector had `coarse_maxima`; the same maxima on 50 random smooth heatmaps.)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

HIT_PX = 20.0   # a detection within this of the label is the TEP (perception_accuracy's failure limit)


def try_windows(det, rgb: np.ndarray, gt: np.ndarray | None, floor: float, k: int) -> list[dict]:
    """The fine window at each coarse peak, strongest first, until one detects."""
    import cv2

    from colibri_core.camera import rescale_px
    from colibri_infer.tep_detector import coarse_maxima

    h, w = rgb.shape[:2]
    ws, hs = max(1, round(w * det.coarse_scale)), max(1, round(h * det.coarse_scale))
    heat = det.heatmap(cv2.resize(rgb, (ws, hs), interpolation=cv2.INTER_AREA))
    cw, ch = det.crop_size

    def dist(p) -> float | None:
        return None if gt is None else float(np.linalg.norm(np.asarray(p, float) - gt))

    out = []
    for x, y, value in coarse_maxima(heat, floor)[:k]:   # the detector's own candidates (coarse_peaks)
        centre = rescale_px(np.array([x, y], float), (w / ws, h / hs))
        tep, _, _ = det._window(rgb, centre, det.crop_size)
        x0 = int(np.clip(round(centre[0] - cw / 2), 0, w - cw))
        y0 = int(np.clip(round(centre[1] - ch / 2), 0, h - ch))
        fine = det.heatmap(rgb[y0:y0 + ch, x0:x0 + cw])
        fy, fx = np.unravel_index(int(np.argmax(fine)), fine.shape)
        out.append({"coarse_peak": value, "coarse_to_label_px": dist(centre), "found": tep is not None,
                    "error_px": None if tep is None else dist(tep), "fine_max": float(fine.max()),
                    "fine_max_to_label_px": dist((fx + x0, fy + y0))})
        if tep is not None:
            break
    return out


def analyse(data: Path, models: Path | None, coarse_min_peak: float | None, floor: float, k: int) -> dict:
    from colibri_core.dataset import read_labels, read_rgb
    from colibri_infer.model_files import resolve_models_dir
    from colibri_infer.tep_detector import TepDetector

    det = TepDetector.from_export(resolve_models_dir(models), coarse_to_fine=True, coarse_fallback=False,
                                  coarse_min_peak=coarse_min_peak, threads=1)
    frames = []
    for i, lab in enumerate(read_labels(data)):
        rgb = read_rgb(data / lab.files["image"])
        gt = np.asarray(lab.tep_px, float) if lab.tep_visible else None
        res = det(rgb)
        rec = {"frame": i, "visible": bool(lab.tep_visible), "found": bool(res.found)}
        if not res.found:
            rec["windows"] = try_windows(det, rgb, gt, floor, k)
        frames.append(rec)
    return {"data": str(data), "coarse_min_peak": coarse_min_peak, "floor": floor, "peaks": k,
            "summary": summarise(frames), "frames": frames}


def summarise(frames: list[dict]) -> dict:
    vis = [f for f in frames if f["visible"]]
    neg = [f for f in frames if not f["visible"]]
    missed = [f for f in vis if not f["found"]]

    def hit(f):
        return any(w["found"] and w["error_px"] is not None and w["error_px"] <= HIT_PX for w in f.get("windows", []))

    def wrong(f):
        return any(w["found"] and not (w["error_px"] is not None and w["error_px"] <= HIT_PX)
                   for w in f.get("windows", []))

    near = [f for f in missed if f.get("windows") and (f["windows"][0]["coarse_to_label_px"] or np.inf) <= HIT_PX]
    return {"visible": len(vis), "missed": len(missed),
            "missed_no_coarse_peak": sum(1 for f in missed if not f.get("windows")),
            "missed_first_peak_at_the_tep": len(near),
            "next_peaks_recover": sum(map(hit, missed)), "next_peaks_wrong": sum(map(wrong, missed)),
            "no_tep_frames": len(neg), "no_tep_detected": sum(f["found"] for f in neg),
            "no_tep_detected_with_next_peaks": sum(1 for f in neg if f["found"] or any(
                w["found"] for w in f.get("windows", [])))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--models", type=Path, default=None)
    ap.add_argument("--coarse-min-peak", type=float, default=0.3, help="as configs/dock/default.yaml")
    ap.add_argument("--floor", type=float, default=0.05, help="coarse maxima above this are tried")
    ap.add_argument("--peaks", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    r = analyse(a.data, a.models, a.coarse_min_peak, a.floor, a.peaks)
    print(json.dumps(r["summary"], indent=1))
    if a.json:
        a.json.write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()
