"""The TEP depth of render-in-the-loop trials re-estimated open loop (issue 14): every trial log of a
`colibri-dock sim --log-dir DIR` run goes through the planner again (`colibri-dock replay --replan`'s
loop) with the log's config and with variants of it, and at the cycle where the log entered the
insertion the fused TEP estimate, the rays' triangulation alone and the hub depths alone are
compared with the simulator's true TEP along the camera->TEP ray. Seconds per variant instead of a
40-trial render run: a depth-fusion setting is screened here before the closed loop measures it.

    .venv/bin/python benchmarks/dock_depth_replay.py --logs DIR \
        --variant "pm0.03: depth.point_motion_mm=0.03" --variant "sigma4: depth.ray_sigma_px=4" [--json OUT]

Open loop: the logged joints and estimates, so each variant sees the rays the logged run took (after
a different decision the logged robot no longer follows the variant's commands; a variant that
retreats where the log did not forgets its rays there). Per variant: |error| median / p90 / max, the
trials over 0.5 mm, the RMS of error / claimed std (1 for an honest std), each source's bias and
spread, and where the pass-through would leave the camera ray (the estimate plus the planner's
overshoot, measured from the true entry; its lateral offset from the true axis is that times the
ray-axis angle's sine: the part of the inside-cannula excursion built before the insertion). A
variant that changes ``perception.learned.hub_scale`` rescales the logged hub sizes
(:func:`colibri_dock.replan.hub_rescale`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def parse_variant(text: str) -> tuple[str, dict]:
    """``"name: a.b=1, c.d=x"`` -> ``(name, {"a": {"b": 1}, "c": {"d": "x"}})`` (the training CLIs'
    ``--set`` parser, :func:`colibri_core.config.parse_sets`, on the comma-separated items)."""
    from colibri_core.config import parse_sets

    name, _, body = text.partition(":")
    if not body.strip():
        raise SystemExit(f"--variant {text!r}: expected 'name: key.path=value[, ...]'")
    try:
        return name.strip(), parse_sets(item.strip() for item in body.split(","))
    except ValueError as exc:
        raise SystemExit(f"--variant {text!r}: {exc}") from None


def _along(point: np.ndarray | None, truth: np.ndarray, u: np.ndarray) -> float | None:
    return None if point is None else float((np.asarray(point, float) - truth) @ u)


def at_insertion(run: dict, config) -> dict | None:
    """The planner's depth estimates at the cycle where the log entered ``insert`` (None: it never did)."""
    from colibri_dock.replan import replan

    seen: dict = {}

    def on_cycle(rec: dict, planner) -> None:
        if seen or rec.get("stage") != "insert" or planner.points.estimate is None or "truth" not in rec:
            return
        truth = np.asarray(rec["truth"]["tep_base"], float)
        u = truth - planner.T_base_cam(np.asarray(rec["q"], float))[:3, 3]
        u /= np.linalg.norm(u)
        est, ray, hub = planner.points.estimate, planner.points.ray_only(), planner.points.hub_only()
        pc = planner.pc
        exit_mm = _along(est.point, truth, u) + min(pc.pass_through_overshoot_sigma * est.along_std_mm,
                                                    pc.pass_through_overshoot_max_mm)
        sin_ray_axis = float(np.linalg.norm(np.cross(u, np.asarray(rec["truth"]["axis_base"], float))))
        seen.update(t=float(rec["t"]), fused_mm=_along(est.point, truth, u), fused_std_mm=est.along_std_mm,
                    exit_mm=exit_mm, exit_lateral_mm=abs(exit_mm) * sin_ray_axis,
                    ray_mm=_along(None if ray is None else ray.point, truth, u),
                    ray_std_mm=None if ray is None else ray.along_std_mm,
                    hub_mm=_along(None if hub is None else hub[0], truth, u),
                    hub_std_mm=None if hub is None else hub[1], retreated=planner.gate_failures > 0)

    replan(run, config, on_cycle=on_cycle)
    return seen or None


def summarize(rows: list[dict]) -> dict:
    """|error| of the fused depth, its honesty (z RMS), each source's bias (mean) and spread, and
    where the pass-through would leave the ray (``exit``: + past the true entry)."""
    rows = [r for r in rows if r]
    e = np.array([r["fused_mm"] for r in rows], float)
    s = np.array([r["fused_std_mm"] for r in rows], float)
    if not len(e):
        return {"trials": 0}
    a = np.abs(e)
    out = {"trials": int(len(e)), "abs_median_mm": float(np.median(a)), "abs_p90_mm": float(np.percentile(a, 90)),
           "abs_max_mm": float(a.max()), "over_0p5_mm": int((a > 0.5).sum()),
           "z_rms": float(np.sqrt(np.mean((e / s) ** 2)))}
    for src in ("fused", "ray", "hub"):
        v = np.array([r[f"{src}_mm"] for r in rows if r.get(f"{src}_mm") is not None], float)
        if len(v):
            out[f"{src}_mean_mm"], out[f"{src}_std_mm"] = float(v.mean()), float(v.std())
    if all("exit_mm" in r for r in rows):
        out["exit_lateral_p95_mm"] = float(np.percentile([r["exit_lateral_mm"] for r in rows], 95))
        out["exit_min_mm"] = float(min(r["exit_mm"] for r in rows))
    return out


def main() -> None:
    from colibri_core.config import ConfigError, config_from_dict, deep_update, dump_config
    from colibri_dock.config import DockConfig
    from colibri_dock.logging_jsonl import LogFormatError
    from colibri_dock.replan import header_config
    from colibri_dock.replay import load_run

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=Path, required=True, help="--log-dir of a colibri-dock sim run")
    ap.add_argument("--variant", action="append", default=[], help="'name: key.path=value[, ...]' (repeatable)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    variants = [("log", {})] + [parse_variant(v) for v in a.variant]
    paths = sorted(a.logs.glob("trial_*.jsonl"))
    if not paths:
        raise SystemExit(f"{a.logs}: no trial_*.jsonl logs")
    per_trial: dict[str, dict] = {name: {} for name, _ in variants}
    for path in paths:
        try:
            run = load_run(path)
            base = header_config(run)
        except LogFormatError as exc:
            print(f"skipped: {exc}")
            continue
        cells = []
        for name, overrides in variants:
            try:
                cfg = config_from_dict(deep_update(dump_config(base), overrides), DockConfig, source=f"variant {name}")
            except ConfigError as exc:
                raise SystemExit(str(exc)) from None
            row = at_insertion(run, cfg)
            per_trial[name][path.stem] = row
            cells.append("no insertion" if row is None else f"{name} {row['fused_mm']:+.2f} "
                         f"({row['fused_std_mm']:.2f})" + (" R" if row["retreated"] else ""))
        print(path.stem, " | ".join(cells), flush=True)
    summary = {name: summarize(list(rows.values())) for name, rows in per_trial.items()}
    print("\n| variant | trials | abs median mm | p90 | max | > 0.5 mm | z RMS | bias fused / ray / hub mm "
          "| std fused / ray / hub mm | exit lateral p95 mm | shallowest exit mm |\n|" + "---|" * 11)
    for name, s in summary.items():
        if s["trials"]:
            def f(k: str, s: dict = s) -> str:
                return "-" if k not in s else f"{s[k]:+.3f}" if k.endswith("mean_mm") else f"{s[k]:.3f}"

            print(f"| {name} | {s['trials']} | {s['abs_median_mm']:.3f} | {s['abs_p90_mm']:.3f} "
                  f"| {s['abs_max_mm']:.3f} | {s['over_0p5_mm']} | {s['z_rms']:.2f} "
                  f"| {f('fused_mean_mm')} / {f('ray_mean_mm')} / {f('hub_mean_mm')} "
                  f"| {f('fused_std_mm')} / {f('ray_std_mm')} / {f('hub_std_mm')} "
                  f"| {f('exit_lateral_p95_mm')} | {f('exit_min_mm')} |")
    if a.json:
        out = {"variants": dict(variants), "summary": summary, "per_trial": per_trial}
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
