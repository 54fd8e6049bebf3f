"""``colibri-train eval pose``: the regressor alone, on crops at the ground-truth TEP.

Metrics: median / mean / p90 of the axis angle error, the share under 5 / 10 / 15 deg (the
paper's Fig. 8 reports 80 % < 10 deg, 94 % < 15 deg on real frames), and how the confidence
ranks the errors (Spearman). Plots: the error histogram with its cumulative share (Fig. 8), the
predicted against the true axis components and tilt (Fig. 7, "comparison between the ground
truths and the pose regression network"), and confidence against error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colibri_core.rotations import angle_between_axes
from colibri_infer.axis_regressor import AxisRegressor, PoseModelError
from colibri_train.data import collect_frames, read_rgb
from colibri_train.pose.task import angle_summary_deg


def load_regressor(ckpt_or_export: str | Path, device: str = "cpu", flip_check: bool = True) -> AxisRegressor:
    """A checkpoint file (torch) or an export folder (ONNX)."""
    p = Path(ckpt_or_export)
    if p.is_dir():
        return AxisRegressor.from_export(p, backend="onnx", flip_check=flip_check)
    return AxisRegressor.from_checkpoint(p, device=device, flip_check=flip_check)


def spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    """Rank correlation (None for fewer than 3 values or a constant input)."""
    from scipy.stats import spearmanr

    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    return float(spearmanr(a, b).statistic)


def tilt_deg(axis_cam: np.ndarray) -> np.ndarray:
    """Angle (deg) between the axis and the direction back to the camera (-Z of the camera)."""
    a = np.asarray(axis_cam, float).reshape(-1, 3)
    return np.degrees(angle_between_axes(a, np.array([[0.0, 0.0, -1.0]])))


def evaluate_pose(regressor: AxisRegressor, data: list[str], progress=None, records=None) -> dict:
    """Per-frame errors and the summary on every frame with an axis label (or on ``records``,
    :class:`colibri_train.data.FrameRecord` s, e.g. a held-out split)."""
    records = collect_frames(data, require="axis") if records is None else list(records)
    frames = []
    for i, rec in enumerate(records):
        rgb = read_rgb(rec)
        tep = np.asarray(rec.label.tep_px, float)
        res = regressor(rgb, tep, rec.dataset.camera)
        gt = rec.label.axis if rec.label.axis_cam is not None else np.asarray(rec.label.R_cam_trocar, float)[:, 2]
        gt = gt / np.linalg.norm(gt)
        frames.append({"key": rec.key, "frame_id": rec.frame_id, "error_deg": float(np.degrees(
            angle_between_axes(res.axis_cam, gt))), "confidence": res.confidence,
            "axis_gt": gt.tolist(), "axis_pred": res.axis_cam.tolist()})
        if progress is not None:
            progress(i + 1, len(records))
    err = np.array([f["error_deg"] for f in frames])
    conf = np.array([f["confidence"] for f in frames])
    return {"summary": angle_summary_deg(err), "confidence_error_spearman": spearman(conf, err),
            "backend": regressor.backend, "model_file": getattr(regressor, "model_file", ""),
            "allocentric": regressor.spec.allocentric,
            "crop": {"size_px": regressor.spec.crop_size_px, "input_size": regressor.spec.input_size,
                     "reference_width": regressor.spec.reference_width},
            "data": [str(d) for d in data], "frames": frames}


def evaluate_pose_checkpoint(ckpt: str | Path, data: list[str], device: str = "cpu", flip_check: bool = True) -> dict:
    p = Path(ckpt)
    if not p.exists():
        raise PoseModelError(f"{p}: checkpoint not found")
    result = evaluate_pose(load_regressor(p, device, flip_check), data)
    result["checkpoint"] = str(p)
    return result


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def error_histogram(ax, err_deg: np.ndarray, label: str | None = None, color=None) -> None:
    """Fig. 8 style: histogram of the angle error with the cumulative share on a twin axis."""
    e = np.asarray(err_deg, float)
    top = max(20.0, float(np.percentile(e, 99)) if e.size else 20.0)
    bins = np.linspace(0, top, 41)
    ax.hist(np.clip(e, 0, top), bins=bins, color=color or "tab:blue", alpha=0.75, label=label)
    ax.set_xlabel("axis angle error (deg)")
    ax.set_ylabel("frames")
    for t in (5, 10, 15):
        ax.axvline(t, color="grey", lw=0.8, ls="--")
    ax2 = ax.twinx()
    xs = np.sort(e)
    ax2.plot(xs, 100 * np.arange(1, xs.size + 1) / max(1, xs.size), color="black", lw=1.2)
    ax2.set_ylabel("cumulative %")
    ax2.set_ylim(0, 101)
    for t in (5, 10, 15):
        ax2.annotate(f"{100 * np.mean(e < t):.0f}% < {t}", (t, 100 * np.mean(e < t)), fontsize=7,
                     xytext=(3, -10), textcoords="offset points")


def write_pose_plots(result: dict, out_dir: str | Path, prefix: str = "pose") -> list[Path]:
    """PNG plots of an :func:`evaluate_pose` result; returns the files written."""
    plt = _mpl()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = result["frames"]
    err = np.array([f["error_deg"] for f in frames])
    gt = np.array([f["axis_gt"] for f in frames]).reshape(-1, 3)
    pr = np.array([f["axis_pred"] for f in frames]).reshape(-1, 3)
    conf = np.array([f["confidence"] for f in frames])
    files = []

    fig, ax = plt.subplots(figsize=(6, 4))
    error_histogram(ax, err)
    s = result["summary"]
    if s.get("n"):
        ax.set_title(f"axis error, n={s['n']}: median {s['median_deg']:.2f} deg")
    fig.tight_layout()
    files.append(out / f"{prefix}_error_hist.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 4, figsize=(14, 3.6))
    for k, name in enumerate("xyz"):
        axes[k].scatter(gt[:, k], pr[:, k], s=6, alpha=0.6)
        axes[k].plot([-1, 1], [-1, 1], color="grey", lw=0.8)
        axes[k].set_xlabel(f"true axis {name}")
        axes[k].set_ylabel(f"predicted axis {name}")
        axes[k].set_xlim(-1, 1)
        axes[k].set_ylim(-1, 1)
    axes[3].scatter(tilt_deg(gt), tilt_deg(pr), s=6, alpha=0.6, c=np.clip(err, 0, 20), cmap="viridis")
    lim = max(1.0, float(np.max(tilt_deg(gt))) if gt.size else 1.0)
    axes[3].plot([0, lim], [0, lim], color="grey", lw=0.8)
    axes[3].set_xlabel("true tilt from the view direction (deg)")
    axes[3].set_ylabel("predicted tilt (deg)")
    fig.tight_layout()
    files.append(out / f"{prefix}_gt_vs_pred.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    axes[0].scatter(tilt_deg(gt), err, s=6, alpha=0.6)
    axes[0].set_xlabel("true tilt from the view direction (deg)")
    axes[0].set_ylabel("axis error (deg)")
    axes[1].scatter(conf, err, s=6, alpha=0.6)
    axes[1].set_xlabel("confidence")
    axes[1].set_ylabel("axis error (deg)")
    fig.tight_layout()
    files.append(out / f"{prefix}_error_vs_tilt_conf.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)
    return files
