"""benchmarks/dock_depth_replay.py: the open-loop depth screen reads the planner's estimate at the
logged insertion; with exact perception the depth is exact and the pass-through's exit is the
planner's overshoot past the true entry, offset from the axis by the ray-axis angle."""

import numpy as np
from typer.testing import CliRunner

from colibri_dock.cli import app


def test_exact_perception_gives_exact_depth_and_the_overshoot_as_exit(tmp_path, benchmark_module):
    from colibri_dock.replan import header_config
    from colibri_dock.replay import load_run

    logs, cfg_file = tmp_path / "logs", tmp_path / "still.yaml"
    # exact: the eye still (a moving TEP biases the rays' triangulation) and the hand-eye exact
    cfg_file.write_text("sim: {trocar_motion_amplitude_mm: 0.0, hand_eye_translation_sigma_mm: 0.0, "
                        "hand_eye_rotation_sigma_rad: 0.0}\n")
    r = CliRunner().invoke(app, ["sim", "--trials", "1", "--seed", "5", "--perception", "oracle",
                                 "--config", str(cfg_file), "--log-dir", str(logs)])
    assert r.exit_code == 0, r.output
    mod = benchmark_module("dock_depth_replay")
    run = load_run(logs / "trial_0000.jsonl")
    cfg = header_config(run)
    row = mod.at_insertion(run, cfg)
    assert row is not None and abs(row["fused_mm"]) < 0.02, row
    pc = cfg.planner
    overshoot = min(pc.pass_through_overshoot_sigma * row["fused_std_mm"], pc.pass_through_overshoot_max_mm)
    assert overshoot > 0.01 and abs(row["exit_mm"] - overshoot) < 0.02
    # the camera ray meets the trocar axis at ~15-35 deg: the exit's lateral offset is that sine of it
    assert 0.25 * overshoot < row["exit_lateral_mm"] < 0.6 * overshoot
    s = mod.summarize([row, None])
    assert s["trials"] == 1 and np.isclose(s["exit_lateral_p95_mm"], row["exit_lateral_mm"])
    assert abs(s["fused_mean_mm"]) < 0.02 and s["fused_std_mm"] == 0.0
