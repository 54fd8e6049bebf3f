"""benchmarks/perception_rate_shipped.py: variants over perception.learned, the per-part timings
(with the shipped models on two synthetic 1280x720 frames; a benchmark's machinery, not its rate)."""

import numpy as np
import pytest


def test_variants_parse_into_the_learned_section_and_bad_ones_are_one_line(benchmark_module):
    rate = benchmark_module("perception_rate_shipped")
    assert rate._variant("roi 96: tracking_roi_px=96, fit.enabled=false") == (
        "roi 96", {"tracking_roi_px": 96, "fit": {"enabled": False}})
    for bad in ("no colon", "name:", ": tracking_roi_px=96", "x: tracking_roi_px"):
        with pytest.raises(SystemExit, match="error: --variant"):
            rate._variant(bad)


def test_rate_times_each_part_with_the_variant_applied(benchmark_module):
    from colibri_core.config import default_config_path
    from colibri_core.transforms import load_transform_yaml
    from colibri_dock.config import load_dock_config
    from colibri_dock.sim.trial import load_sim_setup

    rate = benchmark_module("perception_rate_shipped")
    cfg = load_dock_config()
    camera = load_sim_setup(cfg)[0]
    rgb = np.random.default_rng(0).integers(0, 255, (camera.height, camera.width, 3), dtype=np.uint8)
    T = load_transform_yaml(default_config_path("hand_eye.yaml"))
    learned = cfg.perception.learned.model_copy(update={"pose_precision": "fp"})
    r = rate._rate(camera, [rgb], None, learned, T, frames=2)
    assert len(r["hz"]) == 1 and r["mean_hz"] > 0 and r["parts_ms"]["detector_s"] > 0
    assert sum(r["axis_sources"].values()) == 2
