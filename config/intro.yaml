# Fig. 1: length of the three fixed-θ runs (the uncertainty comes from the case-study scenario file
# loaded before this one: `glyco-guard experiment intro --scenario paper|paper-literal`).
scenario:
  ros__parameters:
    samples: 1152                 # 4 days of 5-min samples from the u0 steady state

/**:
  ros__parameters:
    seed: 1                       # the calibration seed (docs/case_study_calibration.md)
