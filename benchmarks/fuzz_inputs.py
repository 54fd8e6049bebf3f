"""Many fuzzed inputs through the checks of tests/fuzz_properties.py (the suite runs 25 per kind):
every config schema, label lines, models.json, run-log records, camera and hand-eye files, and
protocol frames sent to the simulated robot. Prints how many inputs were tried per kind
(accepted / refused with one line), and the tracebacks, data losses and unsafe motions found
(each stops its kind: hypothesis then shrinks it to a minimal input, printed).

    .venv/bin/python benchmarks/fuzz_inputs.py --examples 2000
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
from pathlib import Path

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
import fuzz_properties as fuzz  # noqa: E402


def _config_check(name: str, model: type):
    def run(doc) -> None:
        fuzz.check_config(name, model, doc)
    return run


def kinds(n: int) -> dict:
    s = settings(max_examples=n, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    out = {}
    for name, (model, path) in fuzz.config_schemas().items():
        base = yaml.safe_load(path.read_text()) or {}
        out[f"config:{name}"] = s(given(fuzz.mutated(base))(_config_check(name, model)))
    out["label line"] = s(given(fuzz.label_lines)(fuzz.check_label_line))
    models = st.one_of(fuzz.mutated(fuzz.models_json_template()), fuzz.values)
    out["models.json"] = s(given(models)(fuzz.check_models_json))
    out["log record"] = s(given(fuzz.log_records)(fuzz.check_log))
    out["camera file"] = s(given(fuzz.camera_files)(fuzz.check_camera_file))
    out["hand-eye file"] = s(given(fuzz.transform_files)(fuzz.check_transform_file))
    out["protocol frame"] = s(given(fuzz.wire_sessions, st.lists(st.floats(0, 0.3), min_size=16, max_size=16))(
        fuzz.check_device))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--examples", type=int, default=1000, help="inputs per kind")
    ap.add_argument("--only", default=None, help="comma-separated kinds")
    args = ap.parse_args()
    runs = kinds(args.examples)
    wanted = args.only.split(",") if args.only else list(runs)
    failures = {}
    rows = []
    for kind in wanted:
        t0 = time.perf_counter()
        try:
            runs[kind]()
        except Exception as exc:  # noqa: BLE001 - report every finding, then go on
            failures[kind] = "".join(traceback.format_exception_only(type(exc), exc)).strip()
        dt = time.perf_counter() - t0
        acc = sum(v for (k, o), v in fuzz.COUNTS.items() if k == kind and o == "accepted")
        ref = sum(v for (k, o), v in fuzz.COUNTS.items() if k == kind and o == "refused")
        rows.append((kind, acc + ref, acc, ref, dt, "FAILED" if kind in failures else "ok"))
        print(f"{kind}: {acc + ref} inputs ({acc} accepted, {ref} refused with one line) in {dt:.0f} s "
              f"{rows[-1][-1]}", flush=True)
    print("\n| input | tried | accepted | refused (one line) | tracebacks / data lost / unsafe | s |")
    print("|---|---|---|---|---|---|")
    for kind, n, acc, ref, dt, status in rows:
        print(f"| {kind} | {n} | {acc} | {ref} | {'0' if status == 'ok' else 'FOUND'} | {dt:.0f} |")
    total = sum(r[1] for r in rows)
    print(f"\n{total} inputs in all; {len(failures)} kind(s) with a finding")
    for kind, text in failures.items():
        print(f"\n{kind}:\n{text}")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
