# The monitor's `signal: mismatch` path over the whole graph, short enough for a test: the filter
# estimates the one-step mismatch, the adaptor learns for 2 FDSA iterations of 6-sample windows, takes
# a 48-sample baseline and watches 12-sample windows of the filter's estimate; the smoke scenario's
# disturbance cut at sample 200 must raise the alarm and re-learning (θ moves) before sample 260.
safety_filter:
  ros__parameters:
    disturbance_estimate: one_step
    estimate_min: 0.2
    estimate_max: 2.0
margin_adaptor:
  ros__parameters:
    fdsa:
      n_eval: 6
      max_iterations: 2
    monitor:
      n_monitor: 12
      baseline_windows: 4
      batch_len: 6
      detector: cusum
      scale: log
      signal: mismatch
scenario:
  ros__parameters:
    samples: 260
