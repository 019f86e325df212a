# The case study with the paper's uncertainty exactly as printed (config/glyco_guard.yaml's
# uncertainty block is already literal): learn θ from 0, J*, 10 monitor windows, all disturbances
# x 0.7 after the 10th window, detection, re-learning, 10 more windows.
scenario:
  ros__parameters:
    samples: 6000                 # cap; the run stops when the adaptor reports 20 windows
    stop_after_windows: 20
    events:
      - {parameter: disturbance_scale, value: 0.7, after_windows: 10}

/**:
  ros__parameters:
    seed: 1                       # the calibration seed (docs/case_study_calibration.md)
