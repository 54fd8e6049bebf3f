"""The detector's min_peak, swept with the runtime's coarse-to-fine + whole-frame fallback on the
validation split of a training set (frames no gradient saw): failure on visible TEPs and the
share of frames without a visible TEP that are detected, per threshold.

    python benchmarks/tep_min_peak_sweep.py --models models --data data/train720 [--json rows.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def measure(models: Path, data: Path) -> list[dict]:
    """Per validation frame: coarse, fine-window and whole-frame peaks and their errors."""
    import cv2

    from colibri_core.dataset import read_rgb
    from colibri_infer.tep_detector import DecoderSettings, TepDetector, decode
    from colibri_train.data import collect_frames, split_frames

    _, val = split_frames(collect_frames([str(data)], require="tep"), 0.1, 0, 1)
    det = TepDetector.from_export(models, coarse_to_fine=True, return_heatmap=False)
    low = DecoderSettings.from_dict({**det.decoder.to_dict(), "min_peak": 0.01})
    det.decoder = low
    rows = []
    for r in val:
        img = read_rgb(r.dataset.root / r.label.files["image"])
        h, w = img.shape[:2]
        ws, hs = round(w * det.coarse_scale), round(h * det.coarse_scale)
        hm_c = det.heatmap(cv2.resize(img, (ws, hs), interpolation=cv2.INTER_AREA))
        tc, cc = decode(hm_c, DecoderSettings.from_dict({**low.to_dict(), "decoder": "subpixel"}))
        tc = (tc + 0.5) * np.array([w / ws, h / hs]) - 0.5
        tf, cf, _ = det._window(img, tc, det.crop_size)
        tw = cw = None
        if min(cc, cf) < 0.5:   # the whole frame only where a threshold <= 0.5 could call for it
            tw, cw = decode(det.heatmap(img), low)
        gt = np.asarray(r.label.tep_px) if r.label.tep_visible else None

        rows.append({"visible": gt is not None, "coarse": float(cc), "fine": float(cf),
                     "whole": None if cw is None else float(cw), "err_fine": _err(tf, gt), "err_whole": _err(tw, gt)})
    return rows


def _err(t, gt) -> float | None:
    return None if (t is None or gt is None) else float(np.linalg.norm(t - gt))


def sweep(rows: list[dict], thresholds: list[float]) -> list[str]:
    out = []
    for mp in thresholds:
        res = []
        for x in rows:
            c, e = (x["fine"], x["err_fine"]) if min(x["coarse"], x["fine"]) >= mp else (x["whole"] or 0.0,
                                                                                           x["err_whole"])
            res.append((x["visible"], c >= mp, e))
        vis = [o for o in res if o[0]]
        neg = [o for o in res if not o[0]]
        fail = np.mean([not f or e is None or e > 20 for _, f, e in vis])
        pck5 = np.mean([f and e is not None and e <= 5 for _, f, e in vis])
        fp = np.mean([f for _, f, _ in neg]) if neg else float("nan")
        out.append(f"| {mp:.2f} | {len(vis)} | {100 * fail:.1f} % | {100 * pck5:.1f} % | {len(neg)} "
                   f"| {100 * fp:.1f} % |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    rows = measure(a.models, a.data)
    if a.json:
        a.json.write_text(json.dumps(rows))
    print("| min_peak | visible | failure | PCK@5 | without TEP | detected |\n|---|---|---|---|---|---|")
    print("\n".join(sweep(rows, [0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5])))


if __name__ == "__main__":
    main()
