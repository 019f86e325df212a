# `paper-robust` (issue #14): the `paper` case study (same plant, uncertainty, calibration, events) plus
# the method options measured best in docs/paper_deviations.md and docs/case_study_calibration.md §6:
#  - FDSA leaves the boundary: start at θ_min + c_1 and mirror a step at the bound (bench/fdsa_boundary.py);
#  - a monitor with a stated false-alarm rate: two-sided CUSUM of log window means (a relative
#    change) of the filter's one-step mismatch estimate mean |m̂ − 1| (signal: mismatch; the cost moves
#    ≈ 1 window sd at the 30 % cut and carries the plant's day-long slow modes, the estimate moves ≈ 6,
#    bench/monitor_signal.py), each window's z clipped to ±2 (one bad hour cannot alarm alone), sd
#    from hour-batch means of a 4-window baseline, alpha = per-window false-alarm probability over the
#    10 counts after a baseline (bench/monitor_detectors.py --signal mismatch; case study §6.6);
#  - the filter predicts with a per-state multiplicative mismatch estimated from the last one-step
#    residual, clipped to [0.2, 2] (`glyco-guard experiment ceiling` measures it);
#  - the analysis adds this plant's ceiling (oracle filter, best θ of ceiling_thetas) on the same samples.
perfusion_sim:
  ros__parameters:
    uncertainty:
      measured_rate_includes_noise: false
      slow_noise: 0.7
      slow_noise_hold_min: 60.0

safety_filter:
  ros__parameters:
    disturbance_estimate: one_step
    estimate_min: 0.2
    estimate_max: 2.0
    estimate_smoothing: 0.0

margin_adaptor:
  ros__parameters:
    fdsa:
      boundary: reflect
      interior_start: true
    monitor:
      detector: cusum
      baseline_windows: 4
      batch_len: 12
      alpha: 0.01
      cusum_k: 0.5
      cusum_horizon: 10
      scale: log
      cusum_clip: 2.0
      signal: mismatch

scenario:
  ros__parameters:
    samples: 6000                 # cap; the run stops when the adaptor reports 20 windows
    stop_after_windows: 20
    events:
      - {parameter: disturbance_scale, value: 0.7, after_windows: 10}
    ceiling: true
    ceiling_thetas: [0.01, 0.02]

/**:
  ros__parameters:
    seed: 1
