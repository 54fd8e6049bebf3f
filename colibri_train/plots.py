"""Evaluation plots (matplotlib, Agg backend): the paper's Fig. 5 (2-D histogram of the TEP
offsets in x and y) and Fig. 6 (histogram of the Euclidean errors), one pair per decoder, and a
sheet of the worst frames drawn with :mod:`colibri_core.overlay`."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_offsets_2d(offsets_px: np.ndarray, path: str | Path, title: str = "TEP offset", clip_px: float = 20.0
                    ) -> Path:
    """Fig. 5: counts of (dx, dy) = detected - ground truth in 1-px bins within +-clip_px
    (offsets beyond are left out and counted in the title, as the paper does with its outliers)."""
    plt = _plt()
    offs = np.asarray(offsets_px, float).reshape(-1, 2)
    inside = np.all(np.abs(offs) <= clip_px, axis=1)
    edges = np.arange(-clip_px - 0.5, clip_px + 0.51, 1.0)
    fig, ax = plt.subplots(figsize=(5.2, 4.4))
    h = ax.hist2d(offs[inside, 0], offs[inside, 1], bins=[edges, edges], cmap="viridis", cmin=1)
    fig.colorbar(h[3], ax=ax, label="frames")
    ax.set_xlabel("offset x [px]")
    ax.set_ylabel("offset y [px]")
    ax.set_aspect("equal")
    ax.set_title(f"{title} ({int((~inside).sum())} beyond {clip_px:g} px omitted)")
    ax.grid(alpha=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_error_hist(errors_px: np.ndarray, path: str | Path, title: str = "TEP error", clip_px: float = 20.0) -> Path:
    """Fig. 6: histogram of the Euclidean pixel errors (0.25 px bins up to ``clip_px``)."""
    plt = _plt()
    err = np.asarray(errors_px, float).reshape(-1)
    inside = err <= clip_px
    fig, ax = plt.subplots(figsize=(5.6, 3.6))
    ax.hist(err[inside], bins=np.arange(0, clip_px + 0.25, 0.25), color="tab:blue", edgecolor="white", linewidth=0.3)
    if err.size:
        ax.axvline(float(np.median(err)), color="tab:red", ls="--", label=f"median {np.median(err):.2f} px")
        ax.axvline(float(np.mean(err)), color="tab:orange", ls=":", label=f"mean {np.mean(err):.2f} px")
        ax.legend()
    ax.set_xlabel("Euclidean error [px]")
    ax.set_ylabel("frames")
    ax.set_title(f"{title} ({int((~inside).sum())} beyond {clip_px:g} px omitted)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_worst_frames(result: dict, decoder: str, path: str | Path, count: int = 8, cols: int = 4,
                      tile_width: int = 320) -> Path | None:
    """The ``count`` frames with the largest error of ``decoder`` (misses first), the ground
    truth (green cross) and the detection (red cross, linked to the truth) drawn by
    :mod:`colibri_core.overlay`; a PNG grid. None when no frame has a ground truth."""
    import cv2

    from colibri_core import overlay
    from colibri_core.camera import rescale_px
    from colibri_core.dataset import Dataset, write_png

    rows = [r for r in result["frames"] if r.get("gt_px") is not None]
    if not rows:
        return None

    def error(r) -> float:
        p = r.get(f"{decoder}_px")
        return np.inf if p is None else float(np.hypot(p[0] - r["gt_px"][0], p[1] - r["gt_px"][1]))

    rows = sorted(rows, key=error, reverse=True)[:count]
    datasets: dict[str, Dataset] = {}
    tiles = []
    for r in rows:
        ds = datasets.setdefault(r["dataset"], Dataset(r["dataset"]))
        label = next(lab for lab in ds.labels if lab.frame_id == r["frame_id"])
        img = np.ascontiguousarray(ds.image(label).copy())
        s = tile_width / img.shape[1]
        img = cv2.resize(img, (tile_width, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
        gt = rescale_px(r["gt_px"], s)  # OpenCV pixel centres under a resize
        pred = r.get(f"{decoder}_px")
        overlay.draw_tep(img, gt, overlay.GROUND_TRUTH, thickness=1)
        if pred is not None:
            pred = rescale_px(pred, s)
            overlay.draw_link(img, gt, pred, overlay.PREDICTION, thickness=1)
            overlay.draw_tep(img, pred, overlay.PREDICTION, thickness=1)
        err = error(r)
        overlay.draw_text(img, f"{r['frame_id']:06d} {'miss' if np.isinf(err) else f'{err:.1f} px'}",
                          (0, img.shape[0] - 17), scale=0.4)
        tiles.append(img)
    grid = []
    for i in range(0, len(tiles), cols):
        row = tiles[i:i + cols] + [np.zeros_like(tiles[0])] * (cols - len(tiles[i:i + cols]))
        grid.append(np.hstack(row))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(path, np.vstack(grid))
    return path
