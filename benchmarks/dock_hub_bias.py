"""Hub-size bias sweep: noisy docking trials with the trocar hub's apparent size scaled (the
``hub_scale:F`` fault: the monocular depth biased by ~(1 - F) of the distance), with the gate's
``rays_after_hub_contradiction`` rule off and on (the shipped config otherwise).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/dock_hub_bias.py [--scales 0.93,0.95,0.97,1.03,1.05]
        [--trials 20] [--seed 2024] [--json OUT.json]

Prints one markdown table: outcomes, lumen pushes, contacts, gate retreats and time to dock.
"""

from __future__ import annotations

import argparse
import json

from colibri_dock.config import load_dock_config
from colibri_dock.sim.metrics import summarize
from colibri_dock.sim.trial import run_simulation

HEADER = ("| hub size x | rays after a contradiction | docked / aborted / violation | trials over the lumen "
          "push limit | eye / trocar contact trials | gate retreats | time to dock s, median / p95 |\n"
          "|---|---|---|---|---|---|---|")


def run_case(scale: float, rays_after: bool, trials: int, seed: int) -> dict:
    cfg = load_dock_config()
    cfg.planner.gate.rays_after_hub_contradiction = rays_after
    results = run_simulation(cfg, trials=trials, seed=seed, perception="noisy", faults=f"hub_scale:{scale:g}")
    return summarize(results)


def row(scale: float, rays_after: bool, s: dict) -> str:
    o, t = s["outcomes"], s["time_to_dock_s"]
    time = "-" if t["median"] is None else f"{t['median']:.2f} / {t['p95']:.2f}"
    return (f"| {scale:g} | {'on' if rays_after else 'off'} | {o.get('docked', 0)} / {o.get('aborted', 0)} / "
            f"{o.get('violation', 0)} | {s['contact']['trials_over_lumen_push']} | "
            f"{s['contact']['trials_with_contact']} | {s['gate']['trials_retreated']} | {time} |")


def parse_scales(text: str) -> list[float]:
    """``--scales``: comma-separated positive factors; anything else is one line."""
    try:
        scales = [float(x) for x in text.split(",")]
    except ValueError:
        scales = []
    if not scales or min(scales) <= 0:
        raise SystemExit(f"error: --scales {text!r}: expected positive factors separated by commas, e.g. 0.97,1.03")
    return scales


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", default="0.93,0.95,0.97,1.03,1.05")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--json", help="write the summaries here")
    args = ap.parse_args()
    scales = parse_scales(args.scales)
    summaries, lines = [], [HEADER]
    for scale in scales:
        for rays_after in (False, True):
            s = run_case(scale, rays_after, args.trials, args.seed)
            summaries.append({"hub_scale": scale, "rays_after_hub_contradiction": rays_after, "summary": s})
            lines.append(row(scale, rays_after, s))
            print(lines[-1], flush=True)
    print(f"\n### Hub-size bias, {args.trials} noisy trials per row, seed {args.seed}\n")
    print("\n".join(lines))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summaries, f, indent=1, default=float)


if __name__ == "__main__":
    main()
