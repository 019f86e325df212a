# The case study (default scenario, issue #7): the paper's uncertainty as printed, plus the minimum
# the paper leaves open made explicit (docs/case_study_calibration.md):
#  - structure (chosen, not fitted): the measured q_glc is the model's uptake at the measured state
#    (the in-line estimate the filter's constraint is written on), not the instantaneous perturbed
#    term; the paper's "model uncertainty" is a slowly varying plant-model mismatch of every
#    reaction term, U(-a, a) per state, redrawn every h minutes, on top of the printed 5 %/0.5 min;
#  - fitted (2 magnitudes, seed 1, Fig. 1's 1.43 and 1.06 only): a = slow_noise, h = slow_noise_hold_min.
perfusion_sim:
  ros__parameters:
    uncertainty:
      measured_rate_includes_noise: false
      slow_noise: 0.7
      slow_noise_hold_min: 60.0

scenario:
  ros__parameters:
    samples: 6000                 # cap; the run stops when the adaptor reports 20 windows
    stop_after_windows: 20
    events:
      - {parameter: disturbance_scale, value: 0.7, after_windows: 10}

/**:
  ros__parameters:
    seed: 1                       # the calibration seed (docs/case_study_calibration.md)
