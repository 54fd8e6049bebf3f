# The noisy perception re-fitted to what the shipped learned perception measurably does at
# 1280x720 with the rig config (issue 14.4), so that the fast simulation predicts the
# render-in-the-loop trials:
#   colibri-dock sim --trials 200 --seed 2024 -c benchmarks/configs/dock_noisy_learned.yaml
# Sources: benchmarks/results/perception.md (test720, 200 held-out renders, rig default without
# the whole-frame pass), BENCHMARKS.md (perception rate at 1280x720), benchmarks/results/dock_hub.md
# and dock_tip.md (hub fit, tip detector on renders).
perception:
  noisy:
    tep_sigma_px: 0.35        # reported TEP median 0.38 px = 1.18 sigma (2D)
    outlier_prob: 0.01        # detections > 20 px off (the failures are mostly misses: dropouts below)
    dropout_prob: 0.2         # 22.7 % of independent frames missed by the coarse pass (tracking finds more)
    axis_sigma_rad: 0.0262    # 1.5 deg per frame and tangent ...
    axis_bias_sigma_rad: 0.0436  # ... + 2.5 deg per trial: the network's error is systematic per view;
    #                           together ~3.5 deg median, the reported per-frame figure (57 % < 5 deg)
    axis_outlier_prob: 0.07   # 7 % of the reported axes > 15 deg
    latency_s: 0.1            # capture -> estimate: the tracking rate at 1280x720 (~10 Hz, 2 cores, alone)
    latency_jitter_s: 0.02
    rate_hz: 10.0             # one estimate per 100 ms; the camera frames in between are not processed
    instrument_hides_px: 8.0  # render trials: the TEP is lost once the tip's pixel is within ~8 px of it
