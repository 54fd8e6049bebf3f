"""TEP accuracy metrics (pure numpy): pixel errors, the paper's "% of the image", PCK, failures.

Errors are measured on frames with a ground-truth TEP ("labelled"); a labelled frame where the
detector finds nothing is a failure and a miss for every PCK threshold, but has no pixel
error. Frames without a TEP (negatives) give the false-positive rate. Percentages (the paper
reports errors relative to the 1280x720 image): x offsets as % of the width, y offsets as % of
the height, Euclidean errors as % of the image diagonal.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

PCK_THRESHOLDS_PX = (2.0, 5.0, 10.0)
FAIL_PX = 20.0


def tep_errors(preds: Sequence[np.ndarray | None], gts: Sequence[np.ndarray | None]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(offsets (M, 2) pred - gt for labelled & found frames, found mask (L,) over labelled frames,
    false positives (K,) over negative frames)."""
    if len(preds) != len(gts):
        raise ValueError(f"{len(preds)} predictions for {len(gts)} ground truths")
    offs, found, fps = [], [], []
    for p, g in zip(preds, gts, strict=True):
        if g is None:
            fps.append(p is not None)
            continue
        found.append(p is not None)
        if p is not None:
            offs.append(np.asarray(p, float) - np.asarray(g, float))
    return (np.asarray(offs, dtype=float).reshape(-1, 2), np.asarray(found, dtype=bool),
            np.asarray(fps, dtype=bool))


def _stats(x: np.ndarray, prefix: str) -> dict[str, float | None]:
    if x.size == 0:
        return {f"{prefix}median": None, f"{prefix}mean": None, f"{prefix}std": None}
    return {f"{prefix}median": float(np.median(x)), f"{prefix}mean": float(np.mean(x)),
            f"{prefix}std": float(np.std(x))}


def tep_metrics(preds: Sequence[np.ndarray | None], gts: Sequence[np.ndarray | None],
                image_size: tuple[int, int], fail_px: float = FAIL_PX,
                pck_px: Sequence[float] = PCK_THRESHOLDS_PX) -> dict[str, float | int | None]:
    """All summary numbers of an evaluation (keys ending in ``_px`` are pixels, ``_pct`` percent)."""
    W, H = image_size
    diag = float(np.hypot(W, H))
    offs, found, fps = tep_errors(preds, gts)
    err = np.linalg.norm(offs, axis=1)
    n_lab = int(found.size)
    out: dict[str, float | int | None] = {"n_frames": len(preds), "n_labelled": n_lab, "n_found": int(found.sum()),
                                          "n_negative": int(fps.size)}
    s = _stats(err, "error_px_")
    out.update({"median_px": s["error_px_median"], "mean_px": s["error_px_mean"], "std_px": s["error_px_std"]})
    out.update({k.replace("error_px_", "") + "_pct": (None if v is None else 100.0 * v / diag)
                for k, v in s.items()})
    if offs.size:
        out["mean_abs_dx_px"] = float(np.mean(np.abs(offs[:, 0])))
        out["mean_abs_dy_px"] = float(np.mean(np.abs(offs[:, 1])))
        out["mean_abs_dx_pct"] = 100.0 * out["mean_abs_dx_px"] / W
        out["mean_abs_dy_pct"] = 100.0 * out["mean_abs_dy_px"] / H
        out["max_px"] = float(err.max())
    else:
        for k in ("mean_abs_dx_px", "mean_abs_dy_px", "mean_abs_dx_pct", "mean_abs_dy_pct", "max_px"):
            out[k] = None
    # PCK over all labelled frames (not found = miss)
    full = np.full(n_lab, np.inf)
    full[found] = err
    for t in pck_px:
        out[f"pck_{t:g}px"] = float(np.mean(full <= t)) if n_lab else None
    out["failure_rate"] = float(np.mean(full > fail_px)) if n_lab else None
    out["not_found_rate"] = float(np.mean(~found)) if n_lab else None
    out["false_positive_rate"] = float(np.mean(fps)) if fps.size else None
    # one number for model selection (lower is better): clipped error, failures / false positives cost fail_px
    costs = np.concatenate([np.minimum(full, fail_px), np.where(fps, fail_px, 0.0)])
    out["score_px"] = float(np.mean(costs)) if costs.size else None
    return out
