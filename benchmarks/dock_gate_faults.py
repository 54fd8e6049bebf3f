"""Gate fault sweep: noisy docking trials with wrong-but-confident perception injected (``--faults``
specs, one row pair each), with one of the pre-insertion gate's boolean rules off and on (``--rule``,
a ``planner.gate`` key; the shipped config otherwise).

The default is the hub-size bias sweep (``hub_scale:F``: the monocular depth biased by ~(1 - F) of
the distance) against ``rays_after_hub_contradiction``; the target-switch sweep of BENCHMARKS (n):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/dock_gate_faults.py [--faults hub_scale:0.97,hub_scale:1.03]
        [--rule rays_after_hub_contradiction] [--trials 20] [--seed 2024] [--json OUT.json]
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/dock_gate_faults.py --rule target_switch \\
        --faults phantom:3@3.0,phantom:5@2.5,tep_bias:3@2.5

Prints one markdown table: outcomes, lumen pushes, contacts, gate retreats and time to dock.
"""

from __future__ import annotations

import argparse
import json

from colibri_dock.config import GateConfig, load_dock_config
from colibri_dock.sim.faults import DockFaults, FaultSpecError
from colibri_dock.sim.metrics import summarize
from colibri_dock.sim.trial import run_simulation

HUB_BIAS = "hub_scale:0.93,hub_scale:0.95,hub_scale:0.97,hub_scale:1.03,hub_scale:1.05"
HEADER = ("| fault | {rule} | docked / aborted / violation | trials over the lumen push limit | "
          "eye / trocar contact trials | gate retreats | time to dock s, median / p95 |\n"
          "|---|---|---|---|---|---|---|")


def run_case(fault: str, rule: str, on: bool, trials: int, seed: int) -> dict:
    cfg = load_dock_config()
    setattr(cfg.planner.gate, rule, on)
    return summarize(run_simulation(cfg, trials=trials, seed=seed, perception="noisy", faults=fault))


def row(fault: str, on: bool, s: dict) -> str:
    o, t = s["outcomes"], s["time_to_dock_s"]
    time = "-" if t["median"] is None else f"{t['median']:.2f} / {t['p95']:.2f}"
    return (f"| `{fault}` | {'on' if on else 'off'} | {o.get('docked', 0)} / {o.get('aborted', 0)} / "
            f"{o.get('violation', 0)} | {s['contact']['trials_over_lumen_push']} | "
            f"{s['contact']['trials_with_contact']} | {s['gate']['trials_retreated']} | {time} |")


def parse_args(faults: str, rule: str) -> list[str]:
    """``--faults`` (comma-separated fault specs, each checked by the sim's parser) and ``--rule`` (a
    boolean ``planner.gate`` key); anything else is one line."""
    rules = [k for k, f in GateConfig.model_fields.items() if f.annotation is bool]
    if rule not in rules:
        raise SystemExit(f"error: --rule {rule!r}: expected a boolean planner.gate key ({', '.join(rules)})")
    specs = [x.strip() for x in faults.split(",") if x.strip()]
    try:
        for spec in specs:
            DockFaults.parse(spec)
    except FaultSpecError as e:
        raise SystemExit(f"error: --faults: {e}") from None
    if not specs:
        raise SystemExit(f"error: --faults {faults!r}: expected fault specs separated by commas, e.g. hub_scale:0.97")
    return specs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--faults", default=HUB_BIAS)
    ap.add_argument("--rule", default="rays_after_hub_contradiction")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--json", help="write the summaries here")
    args = ap.parse_args()
    specs = parse_args(args.faults, args.rule)
    summaries, lines = [], [HEADER.format(rule=args.rule)]
    for fault in specs:
        for on in (False, True):
            s = run_case(fault, args.rule, on, args.trials, args.seed)
            summaries.append({"fault": fault, args.rule: on, "summary": s})
            lines.append(row(fault, on, s))
            print(lines[-1], flush=True)
    print(f"\n### Gate faults against `{args.rule}`, {args.trials} noisy trials per row, seed {args.seed}\n")
    print("\n".join(lines))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summaries, f, indent=1, default=float)


if __name__ == "__main__":
    main()
