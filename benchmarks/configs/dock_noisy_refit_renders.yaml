# Generated on 2026-12-17 from the 40-trial render run (seed 2026, commit e013534):
#   .venv/bin/python benchmarks/dock_refit_noisy.py --logs <--log-dir of the render run> --yaml this.yaml
# Use: colibri-dock sim --trials 200 --seed 2024 -c benchmarks/configs/dock_noisy_refit_renders.yaml
# Since 2026-12-17 (c) the hub bias's mean over trials is modelled (hub_bias_rel_mean; before: left out, and
# hub_bias_rel_sigma was the RMS 0.0125 around zero).
# (The 22-trial re-fit of commit 8d48a7d: benchmarks/results/dock_render/refit_from_22_render_trials.json.)
# perception.noisy re-fitted by benchmarks/dock_refit_noisy.py from 40 render trials (1879 estimates)
perception:
  noisy:
    tep_sigma_px: 0.9941   # robust std per axis; median error 1.81 px
    outlier_prob: 0   # found > 20 px off
    dropout_prob: 0.04005   # 61 misses not hidden by the instrument
    axis_sigma_rad: 0.02974   # per frame, around the trial's mean
    axis_bias_sigma_rad: 0.0316   # per trial; median error 2.79 deg
    axis_outlier_prob: 0   # in the scatter above
    hub_rel_sigma: 0.0149   # 516 hub sizes
    hub_bias_rel_sigma: 0.0057   # per trial, around the mean
    hub_bias_rel_mean: 0.01111   # mean over trials (perception.learned.hub_scale 0.9890 of today's removes it)
    hub_sigma_px: 0   # in the relative terms
    latency_s: 0.1   # sim.render.latency_s
    latency_jitter_s: 0   # fixed in the render loop
    rate_hz: 10   # one estimate per latency
    instrument_hides_px: 8   # 356 estimates hidden
