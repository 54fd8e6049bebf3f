"""benchmarks/dock_refit_noisy.py: the re-fit compares each estimate with the truth at its capture
pose (an oracle's estimates then have no TEP error, also while the camera moves)."""

import importlib.util
import json
from pathlib import Path

from typer.testing import CliRunner

from colibri_dock.cli import app

ROOT = Path(__file__).resolve().parents[2]


def _refit_module():
    spec = importlib.util.spec_from_file_location("dock_refit_noisy", ROOT / "benchmarks" / "dock_refit_noisy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_oracle_estimates_match_the_truth_at_their_capture_pose(tmp_path):
    logs = tmp_path / "logs"
    r = CliRunner().invoke(app, ["sim", "--trials", "2", "--seed", "3", "--perception", "oracle",
                                 "--log-dir", str(logs)])
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in (logs / "trial_0000.jsonl").read_text().splitlines()]
    moving = [x for x in rows if x.get("type") == "cycle" and x["robot"]["moving"]
              and (x.get("estimate") or {}).get("found")]
    assert len(moving) > 10   # estimates taken while the camera moved (the case a one-cycle offset shows in)
    m = _refit_module().measure(logs, hidden_px=8.0)
    assert m["found"] > 50
    assert m["tep_px_median"] < 0.01 and m["tep_sigma_px"] < 0.01, m
