"""benchmarks/dock_loop_frames.py: frames re-rendered at a render trial's logged poses, then through
the learned perception cold; tiny renders (64x36, 1 spp) with the shipped models."""

import json

import numpy as np
import pytest

pytestmark = pytest.mark.blender


@pytest.fixture(scope="module")
def trial_logs(module_tmp):
    from typer.testing import CliRunner

    from colibri_dock.cli import app

    root = module_tmp("loop")
    cfg = root / "dock.yaml"
    cfg.write_text("sim: {time_limit_s: 0.2, render: {latency_s: 0.0}}\n"
                   "perception: {learned: {min_confidence: 0.0, measure_hub: false}}\n")
    r = CliRunner().invoke(app, ["sim", "--perception", "render", "--trials", "1", "--config", str(cfg),
                                 "--render-size", "64x36", "--render-samples", "1", "--log-dir", str(root / "logs")])
    assert r.exit_code == 0, r.output
    return root / "logs"


def test_frames_at_the_logged_poses_and_their_cold_evaluation(trial_logs, tmp_path, benchmark_module):
    lf = benchmark_module("dock_loop_frames")
    n = lf.render(trial_logs, tmp_path / "f.npz", per_trial=2, samples=1, size=(64, 36))
    data = np.load(tmp_path / "f.npz")
    meta = json.loads(str(data["meta"]))
    assert n == 2 and data["rgb"].shape == (2, 36, 64, 3) and data["rgb"].std() > 1.0   # a rendered scene
    assert all(m["stage"] in lf.STAGES and np.allclose(np.asarray(m["T_cam_trocar"])[3], [0, 0, 0, 1]) for m in meta)
    res = lf.evaluate(tmp_path / "f.npz", None, ["perception.learned.coarse_peaks=2"])
    s = res["summary"]
    assert res["overrides"] == {"perception": {"learned": {"coarse_peaks": 2}}}
    assert s["frames"] == 2 and s["found"] + s["missed_tip_over_tep"] + s["missed_otherwise"] == 2
    assert sum(b["found"] for b in s["by_blur"]) == s["found"]
    assert s["hub"]["measured"] == sum(r.get("hub_depth_err_mm") is not None for r in res["rows"]) == 0  # hub off
    for row in res["rows"]:
        assert row["depth_mm"] > 10 and row["blur_px"] >= 0 and ("tep_err_px" in row) == row["found"]


def test_bad_input_is_one_line(benchmark_module, tmp_path, monkeypatch):
    lf = benchmark_module("dock_loop_frames")
    with pytest.raises(SystemExit, match="expected KEY=VALUE"):
        lf._overrides(["perception.learned.coarse_peaks"])
    assert lf._overrides(["a.b=3", "a.c=x"]) == {"a": {"b": 3, "c": "x"}}
    (tmp_path / "trial_0000.jsonl").write_text("not json\n")
    monkeypatch.setattr("sys.argv", ["dock_loop_frames.py", "render", "--logs", str(tmp_path), "--out", "x.npz"])
    with pytest.raises(SystemExit, match="trial_0000.jsonl: not a colibri-dock sim trial log"):
        lf.main()
    assert not (tmp_path / "x.npz").exists()
