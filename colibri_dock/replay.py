"""``colibri-dock replay LOG``: summary, plots, a summary sheet and the annotated video of a run
log (rig or simulation alike).

A cycle record that cannot be used (``"t": "abc"``, a ``q`` of the wrong length, ...) is left
out with one line naming the log's line; a log without one usable cycle is refused.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from colibri_dock.logging_jsonl import LogFormatError, read_log

STAGE_COLOURS = {"acquire": "#dddddd", "align_axis": "#ffe0b3", "align_xy": "#d6eaff", "approach": "#d9f2d9",
                 "insert": "#f2d9f2", "done": "#ffffff", "aborted": "#ffcccc"}

_VECTORS = {"q": 5, "tip_base": 3}


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _vector(x, n: int) -> bool:
    return isinstance(x, list) and len(x) == n and all(_number(v) for v in x)


def record_problem(rec: dict) -> str | None:
    """What makes a cycle or event record unusable (None: usable)."""
    if not _number(rec.get("t")):
        return f"'t' is {rec.get('t')!r}, not a number"
    if rec["type"] != "cycle":
        return None
    for key, n in _VECTORS.items():
        if rec.get(key) is not None and not _vector(rec[key], n):
            return f"'{key}' is not a list of {n} numbers"
    for key in ("plan", "robot", "estimate", "truth"):
        if rec.get(key) is not None and not isinstance(rec[key], dict):
            return f"'{key}' is not an object"
    if not isinstance(rec.get("stage", ""), str):
        return "'stage' is not a string"
    tep = (rec.get("plan") or {}).get("tep_base")
    if tep is not None and not _vector(tep, 3):
        return "'plan.tep_base' is not a list of 3 numbers"
    truth = rec.get("truth")
    if truth is not None and not all(_vector(truth.get(k), 3) for k in ("tep_base", "axis_base", "tip_trocar")):
        return "'truth' lacks tep_base / axis_base / tip_trocar as 3 numbers each"
    return None


def _plan_value(c: dict, key: str) -> float:
    v = (c.get("plan") or {}).get(key, np.nan)
    return float(v) if _number(v) else np.nan


def load_run(path: str | Path) -> dict:
    """Header, cycles (as arrays, plus the records under ``cycles``), events and end record of a
    JSON-lines log; ``skipped``: one line per record left out."""
    recs = read_log(path, line_numbers=True)
    skipped: list[str] = []
    good: list[dict] = []
    for line, r in recs:
        problem = record_problem(r) if r["type"] in ("cycle", "event") else None
        if problem is not None:
            skipped.append(f"{path}: line {line}: {r['type']} record: {problem} (left out)")
        else:
            good.append(r)
    header = next((r for r in good if r["type"] == "header"), {})
    cycles = [r for r in good if r["type"] == "cycle"]
    events = [r for r in good if r["type"] == "event"]
    end = next((r for r in good if r["type"] == "end"), None)
    if not cycles:
        raise LogFormatError(f"{path}: no usable cycle record" + (f" ({len(skipped)} left out)" if skipped else ""))
    t = np.array([c["t"] for c in cycles], float)
    tip = np.array([c.get("tip_base") or [np.nan] * 3 for c in cycles], float)
    q = np.array([c.get("q") or [np.nan] * 5 for c in cycles], float)
    stages = [c.get("stage", "") for c in cycles]
    tep = np.array([(c.get("plan") or {}).get("tep_base") or [np.nan] * 3 for c in cycles], float)
    truth_tip = truth_tep = None
    if all(c.get("truth") for c in cycles):
        truth_tip = np.array([c["truth"]["tip_trocar"] for c in cycles], float)
        truth_tep = np.array([c["truth"]["tep_base"] for c in cycles], float)
    return {"path": str(path), "header": header, "events": events, "end": end, "cycles": cycles, "t": t,
            "tip": tip, "q": q, "stages": stages, "tep_base": tep, "skipped": skipped,
            "axis_err_rad": np.array([_plan_value(c, "axis_err_rad") for c in cycles]),
            "lateral_mm": np.array([_plan_value(c, "lateral_mm") for c in cycles]),
            "remaining_mm": np.array([_plan_value(c, "remaining_mm") for c in cycles]),
            "depth_std_mm": np.array([_plan_value(c, "depth_std_mm") for c in cycles]),
            "paused": np.array([bool(c.get("paused")) for c in cycles]), "tip_trocar": truth_tip,
            "truth_tep_base": truth_tep,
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


def _stage_timeline(ax, run) -> None:
    """One coloured bar per stage span, named."""
    t, stages = run["t"], run["stages"]
    start = 0
    for i in range(1, len(stages) + 1):
        if i == len(stages) or stages[i] != stages[start]:
            t1 = t[min(i, len(t) - 1)]
            ax.barh(0, t1 - t[start], left=t[start], color=STAGE_COLOURS.get(stages[start], "#eeeeee"),
                    edgecolor="k", lw=0.5)
            if t1 - t[start] > 0.04 * max(t[-1] - t[0], 1e-9):
                ax.text(0.5 * (t[start] + t1), 0, stages[start], ha="center", va="center", fontsize=8)
            start = i
    for e in run["events"]:
        if e.get("kind") in ("violation", "pause", "abort", "hand_eye"):
            ax.axvline(e["t"], color="r" if e["kind"] == "violation" else "b", lw=1)
    ax.set_yticks([])
    ax.set_ylabel("stage")


def summary_sheet(run: dict, path: str | Path) -> Path:
    """One PNG: distance to the TEP (the planner's estimate; the truth's in a simulation), axis
    error, the stage timeline (violations red, hand-eye corrections blue) and the tip speed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = run["t"]
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True,
                             gridspec_kw={"height_ratios": [3, 2, 0.8, 2]})
    ax = axes[0]
    _shade(ax, run)
    ax.plot(t, np.linalg.norm(run["tep_base"] - run["tip"], axis=1), color="k", lw=1.2, label="to the TEP estimate")
    if run["truth_tep_base"] is not None:
        ax.plot(t, np.linalg.norm(run["truth_tep_base"] - run["tip"], axis=1), color="tab:green", lw=1, ls="--",
                label="to the true TEP")
    ax.set_ylabel("distance (mm)")
    ax.legend(fontsize=8)
    _shade(axes[1], run)
    axes[1].plot(t, np.degrees(run["axis_err_rad"]), color="k", lw=1)
    axes[1].set_ylabel("axis error (deg)")
    _stage_timeline(axes[2], run)
    _shade(axes[3], run)
    axes[3].plot(t, tip_speed(run), color="k", lw=1)
    axes[3].set_ylabel("tip speed (mm/s)")
    axes[3].set_xlabel("t (s)")
    end = run["end"] or {}
    fig.suptitle(f"{Path(run['path']).name}: {end.get('outcome', 'interrupted')} {end.get('reason', '')}".strip())
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
