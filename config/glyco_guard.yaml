# Base parameters of every node (ROS 2 params-file format). Scenario files in this folder override
# keys of it; in-process experiments read the same files (glyco_guard/params/config.py).
/**:
  ros__parameters:
    seed: 0                       # one seed per run; each node derives its own stream from it

perfusion_sim:
  ros__parameters:
    u_initial: 0.857              # start at the steady state of this input
    reactor:
      volume: 1.0                 # RV
      flow: 1.0                   # RV/day (F_in = F_out)
      xv: 100.0                   # mM, held by the bleed
      glucose_low: 10.0           # mM, medium at u = 1
      glucose_high: 50.0          # mM, medium at u = 0
      guard_eps: 0.01             # mM positivity guard (0 disables)
      medium:                     # non-glucose feed (mM): ILRO base medium, Gln 15, Asp 8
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
    uncertainty:                  # the paper's uncertainty, literally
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

controller:
  ros__parameters:
    u0: 0.857
    p_g0_opt: 35.0
    gain_per_point: 0.08
    exploration: 0.05
    exploration_hold_samples: 1

safety_filter:
  ros__parameters:
    horizon: 3                    # N samples of 5 min
    sample_minutes: 5.0
    substeps: 1                   # RK4 steps per sample in the prediction model
    slack_weight: 1.0e+8          # V_p = 1e8 * sum(eps), as in the paper
    theta: 0.0                    # the margin; set at run time by margin_adaptor
    theta_min: 0.0
    theta_max: 0.2
    deadline_ms: 50.0             # wall clock per sample; later answers -> certified fallback
    fallback_input: 1.0           # after the last certified plan runs out: all low-glucose medium
    solver: sqp_qrqp               # CasADi's active-set QP: no state between solves (docs/filter_solver_choice.md)
    proximal: 1.0e-4              # SQP step damping on u_1.. and slacks (same optimum; 1e-8 stalled)
    stale_timeout_s: 2.0          # steady clock: missing u_desired -> fallback (< the plant's step_timeout_s)
    constraints: [q_glc_max]
    q_glc_max:
      signal: q_glc
      sense: upper
      bound: 1.67
      theta_index: 0

margin_adaptor:
  ros__parameters:
    settle_samples: 0
    fdsa:
      a: 1.2e-3
      A: 3.0
      alpha: 0.906
      c: 0.016
      gamma: 0.4
      n_eval: 48
      rho_learning: 1.0e-3
      consecutive: 1
      max_iterations: 30
      theta0: 0.0
      theta_min: 0.0
      theta_max: 0.2
    monitor:
      n_monitor: 48
      rho_monitor: 0.1
      detector: band              # band (paper) | welch
    cost:
      lam: 10.0
      q_glc_ref: 1.67
      p_g0_opt: 35.0
      penalty: symmetric          # symmetric (default) | one_sided_above | printed

audit_recorder:                    # every parameter: audit_recorder/node.py
  ros__parameters:
    segment_max_seconds: 86400.0
    fsync_interval_s: 0.5           # bounds what an OS crash / power loss can take
    coalesce_s: 0.005               # one wake-up per lockstep burst; a SIGKILL may lose this much
    foreign_rate_budget: 50         # a foreign writer on the graph's topics: this many per s recorded,
                                    # the rest counted and named (0 = record all)

scenario:                         # read by glyco-guard (not a node): what the run does
  ros__parameters:
    samples: 300
    filter: true
    adaptor: true
    events: []
