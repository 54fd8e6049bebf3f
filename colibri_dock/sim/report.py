"""Human-readable reports and plots of a simulation run."""

from __future__ import annotations

import math
from pathlib import Path


def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def markdown_summary(summary: dict, title: str = "Docking simulation") -> str:
    s = summary
    lo, hi = s["success_ci95"]
    t, r = s["time_to_dock_s"], s["ratio_to_optimal"]
    lat, ang = s["lateral_error_mm"], s["axis_error_deg"]
    push = s.get("contact", {}).get("lumen_push_mm", {})
    rows = [
        ("trials", f"{s['trials']}"),
        ("success", f"{s['successes']}/{s['trials']} = {100 * s['success_rate']:.1f} % "
                    f"(95 % Wilson {100 * lo:.1f}-{100 * hi:.1f} %)"),
        ("time to dock (s), median / p95", f"{_f(t['median'])} / {_f(t['p95'])}"),
        ("ratio to time-optimal, median / p95", f"{_f(r['median'])} / {_f(r['p95'])}"),
        ("time-optimal (s), median", _f(s["time_optimal_s"]["median"])),
        ("ratio to time-optimal with the tip-speed cap, median / p95",
         f"{_f(s.get('ratio_to_capped_optimal', {}).get('median'))} / "
         f"{_f(s.get('ratio_to_capped_optimal', {}).get('p95'))}"),
        ("time per stage (s), median: " + ", ".join(s.get("stage_time_s", {})),
         " / ".join(_f(v["median"]) for v in s.get("stage_time_s", {}).values())),
        ("lateral error at entry (mm), median / p95 / max",
         f"{_f(lat['median'], '{:.3f}')} / {_f(lat['p95'], '{:.3f}')} / {_f(lat['max'], '{:.3f}')}"),
        ("axis error at entry (deg), median / p95 / max",
         f"{_f(ang['median'])} / {_f(ang['p95'])} / {_f(ang['max'])}"),
        ("pauses (trials with pauses)", f"{s['pauses']} ({s['trials_with_pauses']})"),
        ("safety violations", f"{s['safety_violations']} {s['violations_by_check'] or ''}".strip()),
        ("eye / trocar contact outside the lumen: trials, penetration mm median / max",
         _contact_cell(s.get("contact", {}))),
        ("lumen push (mm past the lumen wall), median / p95 / max",
         " / ".join(_f(push.get(k), "{:.3f}") for k in ("median", "p95", "max"))),
        ("pre-insertion gate: trials that retreated, aborted by it",
         f"{s.get('gate', {}).get('trials_retreated', 0)}, {s.get('gate', {}).get('trials_aborted', 0)}"),
        ("outcomes", ", ".join(f"{k}: {v}" for k, v in sorted(s["outcomes"].items()))),
    ]
    out = [f"### {title}", "", "| metric | value |", "|---|---|"]
    out += [f"| {k} | {v} |" for k, v in rows]
    return "\n".join(out) + "\n"


def _contact_cell(c: dict) -> str:
    n = c.get("trials_with_contact", 0)
    if not n:
        return "0"
    pen = c["penetration_mm"]
    return f"{n} ({_f(pen['median'], '{:.2f}')} / {_f(pen['max'], '{:.2f}')}; {c.get('bodies')})"


def plot_summary(results: list, out_dir: str | Path) -> list[Path]:
    """Histograms of time to dock, ratio to optimal, lateral and axis errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ok = [r for r in results if r.success]
    files = []
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.5))
    data = [([r.t_dock_s for r in ok], "time to dock (s)"),
            ([r.ratio for r in ok], "ratio to time-optimal"),
            ([r.lateral_mm for r in results if r.lateral_mm is not None], "lateral error at entry (mm)"),
            ([math.degrees(r.axis_err_rad) for r in results if r.axis_err_rad is not None],
             "axis error at entry (deg)")]
    for ax, (vals, label) in zip(axes, data, strict=True):
        vals = [v for v in vals if v is not None]
        if vals:
            ax.hist(vals, bins=min(30, max(5, len(vals) // 3)), color="tab:blue", alpha=0.8)
        ax.set_xlabel(label)
        ax.set_ylabel("trials")
    if results:
        axes[2].axvline(results[0].spec.get("lumen_radius_mm", 0.325), color="r", ls="--", label="lumen radius")
        axes[2].legend()
    fig.tight_layout()
    p = out / "sim_summary.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    files.append(p)
    return files
