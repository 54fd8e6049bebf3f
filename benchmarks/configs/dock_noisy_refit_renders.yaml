# Generated on 2026-12-17 from the first 22 trials of the 40-trial render run (seed 2026, commit 8d48a7d):
#   .venv/bin/python benchmarks/dock_refit_noisy.py --logs <--log-dir of the render run> --yaml this.yaml
# Use: colibri-dock sim --trials 200 --seed 2024 -c benchmarks/configs/dock_noisy_refit_renders.yaml
# Not representable: the hub sizes were +3.2 % too large on average (depth of field / motion blur).
# perception.noisy re-fitted by benchmarks/dock_refit_noisy.py from 22 render trials (1258 estimates)
perception:
  noisy:
    tep_sigma_px: 1.303   # robust std per axis; median error 2.60 px
    outlier_prob: 0   # found > 20 px off
    dropout_prob: 0.005187   # 5 misses not hidden by the instrument
    axis_sigma_rad: 0.03217   # per frame, around the trial's mean
    axis_bias_sigma_rad: 0.04847   # per trial; median error 4.73 deg
    axis_outlier_prob: 0   # in the scatter above
    hub_rel_sigma: 0.03   # 274 hub sizes
    hub_bias_rel_sigma: 0.04904   # mean bias +0.0318
    hub_sigma_px: 0   # in the relative terms
    latency_s: 0.1   # sim.render.latency_s
    latency_jitter_s: 0   # fixed in the render loop
    rate_hz: 10   # one estimate per latency
    instrument_hides_px: 8   # 294 estimates hidden
