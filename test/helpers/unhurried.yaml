# With repeatable.yaml, for bit-for-bit comparisons on a loaded machine: the watchdogs are wall-clock
# too, so under load a late u_desired or adaptor status is (rightly) replaced by the fallback in one
# run and not in the other. Lifted here; pass `--tick-timeout 120` with it.
safety_filter:
  ros__parameters:
    stale_timeout_s: 60.0
perfusion_sim:
  ros__parameters:
    step_timeout_s: 120.0
margin_adaptor:
  ros__parameters:
    status_timeout_s: 60.0
