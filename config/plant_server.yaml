# The virtual DCS (`glyco-guard plant-server`): its supervisory-control contract and, for tests and
# demos, faults on the plant link (glyco_guard/plant_server/dcs_config.py says every field).
plant_server:
  ros__parameters:
    heartbeat_timeout_s: 10.0       # wall s without a heartbeat change -> LOCAL (its own law)
    remote_after_good_writes: 3     # consecutive good setpoint writes before REMOTE again
    local_law: p                    # p: controller_node's P law (no exploration); safe: local_safe_input
    local_safe_input: 1.0           # u = 1: all low-glucose medium, lowers q_glc most
    setpoint_min: 0.0               # a write outside [min, max] or non-finite: BadOutOfRange
    setpoint_max: 1.0
    start_timeout_s: 4.0            # the step clock starts with the first good write, or this long after sample 0
    poll_s: 0.05                    # heartbeat check period (wall s)
    faults: []                      # e.g. {kind: status, at_sample: 5, samples: 2, code: BadSensorFailure, node: q_glc}
