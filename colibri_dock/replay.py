"""``colibri-dock replay LOG``: summary and plots of a run log (rig or simulation alike)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colibri_dock.logging_jsonl import read_log

STAGE_COLOURS = {"acquire": "#dddddd", "align_axis": "#ffe0b3", "align_xy": "#d6eaff", "approach": "#d9f2d9",
                 "insert": "#f2d9f2", "done": "#ffffff", "aborted": "#ffcccc"}


def load_run(path: str | Path) -> dict:
    """Header, cycles (as arrays), events and end record of a JSON-lines log."""
    recs = read_log(path)
    header = next((r for r in recs if r["type"] == "header"), {})
    cycles = [r for r in recs if r["type"] == "cycle"]
    events = [r for r in recs if r["type"] == "event"]
    end = next((r for r in recs if r["type"] == "end"), None)
    if not cycles:
        from colibri_dock.logging_jsonl import LogFormatError

        raise LogFormatError(f"{path}: no cycle records")
    t = np.array([c["t"] for c in cycles])
    tip = np.array([c.get("tip_base") or [np.nan] * 3 for c in cycles], float)
    q = np.array([c.get("q") or [np.nan] * 5 for c in cycles], float)
    stages = [c.get("stage", "") for c in cycles]

    def plan(key):
        return np.array([c.get("plan", {}).get(key, np.nan) for c in cycles], float)

    truth_tip = None
    if all("truth" in c for c in cycles):
        truth_tip = np.array([c["truth"]["tip_trocar"] for c in cycles], float)
    return {"header": header, "events": events, "end": end, "t": t, "tip": tip, "q": q, "stages": stages,
            "axis_err_rad": plan("axis_err_rad"), "lateral_mm": plan("lateral_mm"),
            "remaining_mm": plan("remaining_mm"), "depth_std_mm": plan("depth_std_mm"),
            "paused": np.array([bool(c.get("paused")) for c in cycles]), "tip_trocar": truth_tip,
            "found": np.array([bool((c.get("estimate") or {}).get("found")) for c in cycles])}


def stage_durations(run: dict) -> dict[str, float]:
    out: dict[str, float] = {}
    t, stages = run["t"], run["stages"]
    dt = np.diff(t, append=t[-1])
    for s, d in zip(stages, dt, strict=True):
        out[s] = out.get(s, 0.0) + float(d)
    return out


def summary_text(run: dict) -> str:
    h, end = run["header"], run["end"]
    lines = [f"source: {h.get('source', '?')}  software {h.get('software_version', '?')}  "
             f"config {str(h.get('config_sha256', ''))[:12]}",
             f"cycles: {len(run['t'])}  duration: {run['t'][-1] - run['t'][0]:.2f} s  "
             f"frames with the trocar: {100 * run['found'].mean():.0f} %  paused cycles: {int(run['paused'].sum())}"]
    lines.append("stages: " + ", ".join(f"{k} {v:.2f} s" for k, v in stage_durations(run).items()))
    speed = tip_speed(run)
    lines.append(f"tip speed: median {np.nanmedian(speed):.2f} mm/s, max {np.nanmax(speed):.2f} mm/s")
    for e in run["events"]:
        if e.get("kind") not in ("stage",):
            lines.append(f"event t={e['t']:.2f} {e.get('kind')}: {e.get('detail', '')}")
    if end is not None:
        lines.append(f"outcome: {end.get('outcome')} {end.get('reason', '')}".rstrip())
    else:
        lines.append("outcome: (no end record: the run was interrupted)")
    return "\n".join(lines)


def tip_speed(run: dict) -> np.ndarray:
    t, tip = run["t"], run["tip"]
    if len(t) < 2:
        return np.zeros(len(t))
    v = np.linalg.norm(np.diff(tip, axis=0), axis=1) / np.maximum(np.diff(t), 1e-9)
    return np.append(v, v[-1])


def _shade(ax, run):
    t, stages = run["t"], run["stages"]
    start = 0
    for i in range(1, len(stages) + 1):
        if i == len(stages) or stages[i] != stages[start]:
            ax.axvspan(t[start], t[min(i, len(t) - 1)], color=STAGE_COLOURS.get(stages[start], "#eeeeee"), lw=0)
            start = i


def plot_run(run: dict, out_dir: str | Path) -> list[Path]:
    """trajectory.png (tip in the base frame; in the trocar frame when the truth is logged),
    errors.png (axis error, tip-to-ray offset, remaining distance per stage), speed.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    t, tip = run["t"], run["tip"]
    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(tip[:, 0], tip[:, 1], tip[:, 2], lw=1.5)
    ax.scatter(*tip[0], color="g", label="start")
    ax.scatter(*tip[-1], color="r", label="end")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title("tip, robot base frame")
    ax.legend()
    ax2 = fig.add_subplot(1, 2, 2)
    if run["tip_trocar"] is not None:
        tt = run["tip_trocar"]
        ax2.plot(np.hypot(tt[:, 0], tt[:, 1]), tt[:, 2])
        ax2.axhline(0.0, color="k", lw=0.8)
        ax2.set_xlabel("distance from the trocar axis (mm)")
        ax2.set_ylabel("height above the entry plane (mm)")
        ax2.set_title("tip in the trocar frame (simulation truth)")
    else:
        for i, name in enumerate("xyz"):
            ax2.plot(t, tip[:, i], label=name)
        ax2.set_xlabel("t (s)")
        ax2.set_ylabel("tip (mm)")
        ax2.legend()
    fig.tight_layout()
    files.append(out / "trajectory.png")
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for ax, key, label, scale in ((axes[0], "axis_err_rad", "axis error (deg)", 180 / np.pi),
                                  (axes[1], "lateral_mm", "tip off the camera-TEP ray (mm)", 1.0),
                                  (axes[2], "remaining_mm", "remaining along the ray (mm)", 1.0)):
        _shade(ax, run)
        ax.plot(t, run[key] * scale, color="k", lw=1)
        ax.set_ylabel(label)
    axes[2].set_xlabel("t (s)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in STAGE_COLOURS.values()]
    axes[0].legend(handles, list(STAGE_COLOURS), ncol=4, fontsize=8)
    fig.tight_layout()
    files.append(out / "errors.png")
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(10, 3))
    _shade(ax, run)
    ax.plot(t, tip_speed(run), color="k", lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("tip speed (mm/s)")
    fig.tight_layout()
    files.append(out / "speed.png")
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)
    return files
