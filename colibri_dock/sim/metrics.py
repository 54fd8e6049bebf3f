"""Summary statistics of simulated docking trials."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (``z`` for other levels)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def _stats(values: list[float]) -> dict:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return {"n": 0, "median": None, "p95": None, "mean": None, "max": None}
    return {"n": int(v.size), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "mean": float(v.mean()), "max": float(v.max())}


def summarize(results: list) -> dict:
    """Success rate (+ Wilson 95 %), time to dock, ratio to time-optimal, final errors,
    pauses, safety violations, outcomes."""
    n = len(results)
    ok = [r for r in results if r.success]
    lo, hi = wilson_interval(len(ok), n)
    violations = Counter(v for r in results for v in r.violations)
    return {
        "trials": n,
        "successes": len(ok),
        "success_rate": len(ok) / n if n else 0.0,
        "success_ci95": [lo, hi],
        "time_to_dock_s": _stats([r.t_dock_s for r in ok]),
        "time_total_s": _stats([r.t_total_s for r in ok]),
        "time_optimal_s": _stats([r.t_min_s for r in ok]),
        "ratio_to_optimal": _stats([r.ratio for r in ok]),
        "ratio_to_capped_optimal": _stats([getattr(r, "ratio_capped", None) for r in ok]),
        "lateral_error_mm": _stats([r.lateral_mm for r in results if r.lateral_mm is not None]),
        "inside_lateral_max_mm": _stats([getattr(r, "inside_lateral_max_mm", None) for r in ok]),
        "contact": contact_summary(results),
        "gate": {"trials_retreated": int(sum(1 for r in results if (getattr(r, "gate", None) or {}).get("failures"))),
                 "trials_aborted": int(sum(1 for r in results if r.reason.startswith("pre-insertion gate failed")))},
        "axis_error_deg": _stats([math.degrees(r.axis_err_rad) for r in results if r.axis_err_rad is not None]),
        "tep_error_mm": _stats([r.tep_err_mm for r in results if r.tep_err_mm is not None]),
        "tip_states": dict(Counter(r.tip.get("state", "off") for r in results if getattr(r, "tip", None))),
        "tip_residual_px": _stats([r.tip.get("residual_px") for r in results if getattr(r, "tip", None)]),
        "tip_calibration_error_px": _stats([r.tip.get("calibration_error_px") for r in results
                                            if getattr(r, "tip", None)]),
        "stage_time_s": {k: _stats([r.stage_times.get(k) for r in ok])
                         for k in ("acquire", "align_axis", "align_xy", "approach", "insert")},
        "pauses": int(sum(r.pauses for r in results)),
        "trials_with_pauses": int(sum(1 for r in results if r.pauses)),
        "safety_violations": int(sum(violations.values())),
        "violations_by_check": dict(violations),
        "outcomes": dict(Counter(r.outcome for r in results)),
        "ended_stopped": int(sum(1 for r in results if r.stopped)),
        "failures": [{"index": r.index, "outcome": r.outcome, "reason": r.reason, "lateral_mm": r.lateral_mm}
                     for r in results if not r.success][:50],
    }


def contact_summary(results: list) -> dict:
    """The instrument vs the eye and the trocar (``sim.contact``): trials with a contact outside
    the lumen, their penetration depths, the bodies touched, and the lumen push (all trials)."""
    recs = [getattr(r, "contact", None) or {} for r in results]
    touched = [c for c in recs if c.get("body")]
    return {
        "trials_with_contact": len(touched),
        "penetration_mm": _stats([c["max_penetration_mm"] for c in touched]),
        "bodies": dict(Counter(c["body"] for c in touched)),
        "first_stage": dict(Counter(c.get("first_stage") for c in touched)),
        "lumen_push_mm": _stats([c.get("max_lumen_push_mm") for c in recs if c]),
        "trials_over_lumen_push": int(sum(1 for c in recs if "lumen_push" in c.get("checks", []))),
    }
