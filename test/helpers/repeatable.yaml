# A wall-clock deadline is by design not repeatable: under load one run may discard a late answer
# (certified fallback) where the other used it. Bit-for-bit comparisons therefore lift the deadline;
# the deadline path itself is tested with injected delays (test/test_safety_filter_policy.py).
safety_filter:
  ros__parameters:
    deadline_ms: 60000.0
