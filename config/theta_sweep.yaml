# Fig. 5: the fixed-θ grid and run lengths (uncertainty from the case-study scenario loaded first).
scenario:
  ros__parameters:
    sweep:
      points: 16                  # θ values over [0, theta_max]
      theta_max: 0.1
      seeds: 3                    # runs per θ (seeds 100*seed + 0..2)
      windows: 7                  # 48-sample windows per run after the warm-up -> 21 per θ
      warmup: 48
