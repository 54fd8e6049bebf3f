"""The two-stage evaluation: TEP detector -> crop at the detected TEP -> axis regressor, on single
frames and with the paper's 7-frame filters on sequences.

Sequences: frames whose label ``params[sequence_key]`` (default ``sequence``; ``label-marker``
writes it) is equal, in frame-id order, per dataset folder; with ``consecutive=True`` each folder's
frames in id order form sequences split at gaps in the ids (frames extracted from a video).
Frames of no sequence are evaluated alone (the filters need a sequence). The filters are causal,
as at run time: the output at frame i uses frames i-6..i of its sequence; a frame where the
detector finds nothing is a gap in the window.

Rows of the axis table (errors against the labelled axis, in degrees):
- ``pose only (GT TEP)``: the regressor on the crop at the ground-truth TEP (the upper bound);
- ``two-stage``: crop at the detector's TEP, single frame;
- ``two-stage + TEP filter``: crop at the 7-frame filtered TEP;
- ``two-stage + TEP filter + Markley``: and the 7 axes averaged with Markley (the paper's);
- ``two-stage + TEP filter + robust mean``: the robust axis mean instead.
Frames with no output (TEP not found) count in ``missing``, not in the error statistics.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from colibri_core.rotations import angle_between_axes
from colibri_infer.averaging import MarkleyAxisFilter, RobustAxisFilter
from colibri_infer.axis_regressor import AxisRegressor
from colibri_train.data import collect_frames, read_rgb
from colibri_train.pose.evaluate import error_histogram, load_regressor
from colibri_train.pose.task import angle_summary_deg

ROWS = ("pose only (GT TEP)", "two-stage", "two-stage + TEP filter", "two-stage + TEP filter + Markley",
        "two-stage + TEP filter + robust mean")


def group_sequences(records, sequence_key: str | None = "sequence", consecutive: bool = False) -> list[list]:
    """Records grouped into sequences (lists in frame-id order); lone frames are 1-long."""
    groups: dict[tuple, list] = defaultdict(list)
    singles = []
    for r in records:
        key = None if sequence_key is None else r.label.params.get(sequence_key)
        if key is not None:
            groups[(str(r.dataset.root), str(key))].append(r)
        elif consecutive:
            groups[(str(r.dataset.root), None)].append(r)
        else:
            singles.append([r])
    out = []
    for (_, key), recs in groups.items():
        recs = sorted(recs, key=lambda r: r.frame_id)
        if key is None:  # split at gaps of the frame ids
            run = [recs[0]]
            for r in recs[1:]:
                if r.frame_id != run[-1].frame_id + 1:
                    out.append(run)
                    run = []
                run.append(r)
            out.append(run)
        else:
            out.append(recs)
    return out + singles


def _px_summary(err_px: list[float]) -> dict:
    e = np.asarray(err_px, float)
    if e.size == 0:
        return {"n": 0}
    return {"n": int(e.size), "median_px": float(np.median(e)), "mean_px": float(np.mean(e)),
            "std_px": float(np.std(e)), "pct_over_20px": float(100 * np.mean(e > 20))}


def _gt_axis(rec) -> np.ndarray:
    lab = rec.label
    a = lab.axis if lab.axis_cam is not None else np.asarray(lab.R_cam_trocar, float)[:, 2]
    return a / np.linalg.norm(a)


def evaluate_pipeline_models(detector, regressor: AxisRegressor, data: list[str], window: int = 7,
                             sequence_key: str | None = "sequence", consecutive: bool = False,
                             progress=None) -> dict:
    """Run the two stages over ``data`` (frames need TEP and axis labels)."""
    from colibri_infer.temporal import TepTemporalFilter

    records = collect_frames(data, require="axis")
    sequences = group_sequences(records, sequence_key, consecutive)
    plain_reg = AxisRegressor(regressor.infer, regressor.spec, flip_check=False, backend=regressor.backend)
    frames = []
    errs: dict[str, list[float]] = {r: [] for r in ROWS}
    missing = dict.fromkeys(ROWS, 0)
    tep_single, tep_filtered = [], []
    found = 0
    done = 0
    for seq in sequences:
        tep_filter = TepTemporalFilter(window=window)
        markley = MarkleyAxisFilter(window=window)
        robust = RobustAxisFilter(window=window)
        in_seq = len(seq) > 1
        for rec in seq:
            rgb = read_rgb(rec)
            cam = rec.dataset.camera
            gt_tep = np.asarray(rec.label.tep_px, float)
            gt = _gt_axis(rec)
            det = detector(rgb)
            tep = None if det.tep_px is None else np.asarray(det.tep_px, float)
            f: dict = {"key": rec.key, "frame_id": rec.frame_id, "sequence": rec.label.params.get(sequence_key)
                       if sequence_key else None, "tep_gt": gt_tep.tolist(),
                       "tep_det": None if tep is None else tep.tolist(), "tep_confidence": float(det.confidence)}
            out: dict[str, np.ndarray | None] = dict.fromkeys(ROWS)
            out[ROWS[0]] = plain_reg(rgb, gt_tep, cam).axis_cam
            axis_conf = None
            if tep is not None:
                found += 1
                tep_single.append(float(np.linalg.norm(tep - gt_tep)))
                res = regressor(rgb, tep, cam)
                out[ROWS[1]] = res.axis_cam
                axis_conf = res.confidence
            if in_seq:
                ftep = tep_filter.update(tep)
                f["tep_filtered"] = None if ftep is None else ftep.tolist()
                if ftep is not None:
                    tep_filtered.append(float(np.linalg.norm(ftep - gt_tep)))
                    a = plain_reg(rgb, ftep, cam).axis_cam
                    out[ROWS[2]] = a
                else:
                    a = None
                out[ROWS[3]] = markley.update(a)
                out[ROWS[4]] = robust.update(a)
            for row in ROWS:
                if not in_seq and row in ROWS[2:]:
                    continue
                if out[row] is None:
                    missing[row] += 1
                    f[row] = None
                else:
                    e = float(np.degrees(angle_between_axes(out[row], gt)))
                    errs[row].append(e)
                    f[row] = e
            f["axis_confidence"] = axis_conf
            frames.append(f)
            done += 1
            if progress is not None:
                progress(done, len(records))
    axis = {row: {**angle_summary_deg(np.array(errs[row])), "missing": missing[row]} for row in ROWS}
    n = len(records)
    return {
        "n_frames": n, "n_sequences": sum(len(s) > 1 for s in sequences),
        "n_frames_in_sequences": sum(len(s) for s in sequences if len(s) > 1), "window": window,
        "tep": {"found": found, "found_pct": 100.0 * found / max(1, n), "single": _px_summary(tep_single),
                "filtered": _px_summary(tep_filtered)},
        "axis": axis, "data": [str(d) for d in data], "frames": frames,
    }


def evaluate_pipeline(tep_ckpt: str | Path, pose_ckpt: str | Path, data: list[str], device: str = "cpu",
                      window: int = 7, sequence_key: str | None = "sequence", consecutive: bool = False,
                      decoder: str | None = "subpixel", coarse_to_fine: bool = False) -> dict:
    """Load both models (checkpoints, or export folders for ONNX) and evaluate."""
    from colibri_infer.tep_detector import TepDetector

    tep_p = Path(tep_ckpt)
    if not tep_p.exists():
        raise FileNotFoundError(f"{tep_p}: TEP checkpoint not found")
    if tep_p.is_dir():
        detector = TepDetector.from_export(tep_p, backend="onnx", decoder=decoder, coarse_to_fine=coarse_to_fine)
    else:
        detector = TepDetector.from_checkpoint(tep_p, device=device, decoder=decoder, coarse_to_fine=coarse_to_fine)
    if hasattr(detector, "return_heatmap"):
        detector.return_heatmap = False
    pose_p = Path(pose_ckpt)
    if not pose_p.exists():
        raise FileNotFoundError(f"{pose_p}: pose checkpoint not found")
    regressor = load_regressor(pose_p, device)
    result = evaluate_pipeline_models(detector, regressor, data, window, sequence_key or "sequence", consecutive)
    result.update({"tep_checkpoint": str(tep_p), "pose_checkpoint": str(pose_p), "decoder": decoder,
                   "coarse_to_fine": coarse_to_fine})
    return result


def write_pipeline_plots(result: dict, out_dir: str | Path) -> list[Path]:
    """Per-row error histograms (Fig. 8 style) and the TEP error histogram."""
    from colibri_train.pose.evaluate import _mpl

    plt = _mpl()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = [r for r in ROWS if result["axis"].get(r, {}).get("n")]
    files = []
    fig, axes = plt.subplots(1, max(1, len(rows)), figsize=(4.5 * max(1, len(rows)), 3.6), squeeze=False)
    for ax, row in zip(axes[0], rows, strict=False):
        e = np.array([f[row] for f in result["frames"] if f.get(row) is not None])
        error_histogram(ax, e)
        ax.set_title(f"{row}\nmedian {np.median(e):.2f} deg", fontsize=8)
    fig.tight_layout()
    files.append(out / "pipeline_axis_error_hist.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    det = [np.linalg.norm(np.subtract(f["tep_det"], f["tep_gt"])) for f in result["frames"] if f["tep_det"]]
    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.hist(np.clip(det, 0, 30), bins=60, color="tab:orange")
    ax.set_xlabel("TEP error (px, clipped at 30)")
    ax.set_ylabel("frames")
    fig.tight_layout()
    files.append(out / "pipeline_tep_error_hist.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files
