"""Evaluation plots (matplotlib, Agg backend): the paper's Fig. 5 (2-D histogram of the TEP
offsets in x and y) and Fig. 6 (histogram of the Euclidean errors), one pair per decoder."""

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
