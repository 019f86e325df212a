"""Exit codes a node and its supervisor agree on (no rclpy here: the supervisor reads it early)."""

# the node refused what it was given to resume from (a state file it will not load): sysexits'
# EX_CONFIG; a restart would read the same file, so the supervisor does not respawn it
EXIT_REFUSED = 78
