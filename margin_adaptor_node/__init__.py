"""margin_adaptor_node: learns the constraint margin θ of the predictive filter online.

Plain Python cores (no ROS import), wrapped by the node:
- violation_cost: per-sample cost L̄_k = λ·max(0, q_glc − q_glc_ref) + P_k.
- fdsa: the FDSA/SPSA learner over window means, with projected evaluation points.
- monitor: the paper's ±ρ·J* band and a Welch t-test detector.
- adaptor: the ask/tell state machine (learning → baseline → monitoring → re-learning) with atomic,
  resumable JSON state, history and status().
- synthetic: a noisy cost with a known optimum for tuning and tests.
"""
