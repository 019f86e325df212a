/**/perfusion_sim:
  ros__parameters:
    u_initial: 0.857
    reactor:
      volume: 1.0
      flow: 1.0
      xv: 100.0
      glucose_low: 10.0
      glucose_high: 50.0
      guard_eps: 0.01
      medium:
        Ile: 4.0
        Leu: 4.0
        Met: 2.0
        Phe: 2.5
        Thr: 4.0
        Trp: 3.0
        Tyr: 3.0
        Val: 5.0
        Lys: 4.0
        Ser: 5.0
        Asn: 8.0
        Pro: 4.0
        NH4: 2.5
        Lac: 0.0
        Gly: 1.0
        Cys: 2.0
        Ala: 0.0
        Gln: 15.0
        Glu: 5.0
        Asp: 8.0
    uncertainty:
      state_noise: 0.05
      state_noise_hold_min: 0.5
      slow_noise: 0.0
      slow_noise_hold_min: 60.0
      pg0_noise: 0.5
      input_delay_max_min: 0.5
      input_uncertainty: 0.0
      disturbance_scale: 1.0
      measured_rate_includes_noise: true
    glycosylation:
      model: michaelis_menten
      q_ref: 1.67
      p_ref: 35.0
      gamma_max: 1.0
    use_sim_time: false
    seed: 0
    mode: lockstep
    samples: 400
    time_scale: 1.0
    wait_for_tick: true
/**/controller:
  ros__parameters:
    u0: 0.857
    p_g0_opt: 35.0
    gain_per_point: 0.08
    exploration: 0.05
    exploration_hold_samples: 1
    use_sim_time: true
    seed: 0
/**/safety_filter:
  ros__parameters:
    horizon: 3
    sample_minutes: 5.0
    substeps: 1
    slack_weight: 100000000.0
    theta: 0.0
    theta_min: 0.0
    theta_max: 0.2
    deadline_ms: 50.0
    fallback_input: 1.0
    solver: sqp_qpoases
    stale_timeout_s: 5.0
    constraints:
    - q_glc_max
    q_glc_max:
      signal: q_glc
      sense: upper
      bound: 1.67
      theta_index: 0
    use_sim_time: true
    mode: lockstep
    wait_for_adaptor: true
    reactor:
      volume: 1.0
      flow: 1.0
      xv: 100.0
      glucose_low: 10.0
      glucose_high: 50.0
      guard_eps: 0.01
      medium:
        Ile: 4.0
        Leu: 4.0
        Met: 2.0
        Phe: 2.5
        Thr: 4.0
        Trp: 3.0
        Tyr: 3.0
        Val: 5.0
        Lys: 4.0
        Ser: 5.0
        Asn: 8.0
        Pro: 4.0
        NH4: 2.5
        Lac: 0.0
        Gly: 1.0
        Cys: 2.0
        Ala: 0.0
        Gln: 15.0
        Glu: 5.0
        Asp: 8.0
/**/margin_adaptor:
  ros__parameters:
    settle_samples: 0
    fdsa:
      a: 0.0012
      A: 3.0
      alpha: 0.906
      c: 0.016
      gamma: 0.4
      n_eval: 48
      rho_learning: 0.001
      consecutive: 1
      max_iterations: 30
      theta0: 0.0
      theta_min: 0.0
      theta_max: 0.2
    monitor:
      n_monitor: 48
      rho_monitor: 0.1
      detector: band
    cost:
      lam: 10.0
      q_glc_ref: 1.67
      p_g0_opt: 35.0
      penalty: symmetric
    use_sim_time: true
    state_path: /work/main/tmpnenzh782/norec0/margin_adaptor_state.json
/**/audit_recorder:
  ros__parameters:
    segment_max_seconds: 86400.0
    use_sim_time: true
    output_dir: /work/main/tmpnenzh782/norec0/bag
