"""Proof that a refactor left the docking behaviour alone (issue 17): run the same simulated trials
from two trees and compare every trial's result, field by field.

``run`` runs, from the code of ``--tree`` (a checkout or ``git worktree``, first on PYTHONPATH):
noisy perception 200 trials seed 2024, 12 injected fault kinds x 12 trials seed 77 and 20 oracle
trials seed 5, each with ``--json`` into ``--out``. ``compare`` reads two such folders and reports,
per file, whether every trial is identical (wall-clock fields aside); the exit code is 1 on any
difference.

    git worktree add /tmp/before <commit>
    .venv/bin/python benchmarks/dock_same_trials.py run --tree /tmp/before --out runs/same/before
    .venv/bin/python benchmarks/dock_same_trials.py run --tree . --out runs/same/after
    .venv/bin/python benchmarks/dock_same_trials.py compare runs/same/before runs/same/after
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

FAULTS = ["overspeed@1.5", "jump@2", "noncompliant_ttl@1", "stale@2", "deep:3", "stall:x@3", "robot_fault@3",
          "link_loss@3", "tep_bias:3", "phantom:2", "axis_flip", "hub_scale:1.3"]
SKIP = ("wall", "elapsed", "real_s")   # keys holding wall-clock time


def runs() -> list[tuple[str, list[str]]]:
    """``(name, sim arguments)`` of every set."""
    sets = [("noisy200", ["--trials", "200", "--seed", "2024", "--perception", "noisy"])]
    for f in FAULTS:
        name = "f_" + f.replace(":", "_").replace("@", "_").replace(".", "_")
        sets.append((name, ["--trials", "12", "--seed", "77", "--perception", "noisy", "--faults", f]))
    sets.append(("oracle20", ["--trials", "20", "--seed", "5", "--perception", "oracle"]))
    return sets


def run(tree: Path, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(tree.resolve()), "OMP_NUM_THREADS": "1"}
    exe = Path(sys.executable).parent / "colibri-dock"
    for name, args in runs():
        cmd = [str(exe), "sim", *args, "--json", str(out / f"{name}.json")]
        with open(out / f"{name}.out", "w") as log:
            rc = subprocess.run(cmd, cwd=tree, env=env, stdout=log, stderr=subprocess.STDOUT).returncode
        print(f"{name}: rc {rc}", flush=True)


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items() if not any(s in k for s in SKIP)}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    return x


def _trials(path: Path) -> list[dict]:
    return [_clean(json.loads(line)) for line in path.read_text().splitlines()] if path.exists() else []


def compare(a: Path, b: Path) -> int:
    """Per file: identical or the first differing trial and its keys; the number of differing files."""
    differ = total = 0
    for fa in sorted(a.glob("*.trials.jsonl")):
        ra, rb = _trials(fa), _trials(b / fa.name)
        total += len(ra)
        if ra == rb:
            print(f"{fa.name}: {len(ra)} trials identical (docked {sum(r['success'] for r in ra)})")
            continue
        differ += 1
        first = next((i for i, (x, y) in enumerate(zip(ra, rb, strict=False)) if x != y), min(len(ra), len(rb)))
        keys = [] if first >= min(len(ra), len(rb)) else [k for k in ra[first] if ra[first].get(k) != rb[first].get(k)]
        print(f"{fa.name}: DIFFER ({len(ra)} vs {len(rb)} trials; first at trial {first}: {keys[:8]})")
    print(f"{total} trials, {differ} file(s) differ")
    return differ


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--tree", type=Path, required=True)
    r.add_argument("--out", type=Path, required=True)
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = ap.parse_args()
    if args.cmd == "run":
        run(args.tree, args.out)
    else:
        sys.exit(1 if compare(args.a, args.b) else 0)


if __name__ == "__main__":
    main()
