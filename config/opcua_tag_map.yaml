# The OPC UA tag map of the virtual DCS (`glyco-guard plant-server`): what `glyco-guard run --plant
# opcua --tag-map FILE` reads and writes. For a real plant copy this file and change endpoint,
# security and the NodeIds (docs/deployment.md "On a real plant"). Paths are relative to this file.
# A value reaches the graph as raw * scale + offset (in the unit the graph uses:
# glyco_ros/measurement_msg.py); range is checked on that value; max_age_s on its SourceTimestamp.
endpoint: opc.tcp://127.0.0.1:4840/glyco_guard/
namespace_uri: urn:glyco_guard:virtual_dcs     # NodeIds without ns= are in this namespace
security:
  policy: Basic256Sha256        # or Aes256Sha256RsaPss; None only with allow_insecure (loudly logged)
  mode: SignAndEncrypt
  certificate: ../pki/gateway_cert.der     # `glyco-guard opcua cert --out pki --name gateway`
  private_key: ../pki/gateway_key.pem
  trust_dir: ../pki/trusted_servers        # the DCS's certificate(s); or pin one:
  # server_certificate_sha256: 3f1c...      # SHA-256 of the server certificate's DER (64 hex digits)
future_tolerance_s: 2.0       # a SourceTimestamp this far ahead of the gateway's clock is refused
defaults:
  max_age_s: 30.0             # a value older than this when read is refused (per entry below too)
trigger: s=Bioreactor.sample              # written last for each new sample: the gateway reads then
setpoint: s=Bioreactor.u_setpoint         # the certified input, 0..1
setpoint_sample: s=Bioreactor.setpoint_sample   # the sample it answers (same write request)
heartbeat: s=Bioreactor.heartbeat         # incremented with every write; the DCS sheds when it stops
measurement:
  t_min: {node: s=Bioreactor.t_min, unit: "min", range: [0, 100000000.0]}
  q_glc: {node: s=Bioreactor.q_glc, unit: "pmol/(cell day)", range: [0, 20]}
  p_g0: {node: s=Bioreactor.p_g0, unit: "%", range: [0, 100]}
  q_glc_nominal: {node: s=Bioreactor.q_glc_nominal, unit: "pmol/(cell day)", range: [0, 20]}
  p_g0_true: {node: s=Bioreactor.p_g0_true, unit: "%", range: [0, 100]}
  mu: {node: s=Bioreactor.mu, unit: "1/day", range: [-2, 5]}
  u_applied: {node: s=Bioreactor.u_applied, unit: "1", range: [0, 1]}
  delay_min: {node: s=Bioreactor.delay_min, unit: "min", range: [0, 600]}
  disturbance_scale: {node: s=Bioreactor.disturbance_scale, unit: "1", range: [0, 10]}
  x.Ile: {node: s=Bioreactor.x.Ile, unit: "mM", range: [0, 1000]}
  x.Leu: {node: s=Bioreactor.x.Leu, unit: "mM", range: [0, 1000]}
  x.Met: {node: s=Bioreactor.x.Met, unit: "mM", range: [0, 1000]}
  x.Phe: {node: s=Bioreactor.x.Phe, unit: "mM", range: [0, 1000]}
  x.Thr: {node: s=Bioreactor.x.Thr, unit: "mM", range: [0, 1000]}
  x.Trp: {node: s=Bioreactor.x.Trp, unit: "mM", range: [0, 1000]}
  x.Tyr: {node: s=Bioreactor.x.Tyr, unit: "mM", range: [0, 1000]}
  x.Val: {node: s=Bioreactor.x.Val, unit: "mM", range: [0, 1000]}
  x.Lys: {node: s=Bioreactor.x.Lys, unit: "mM", range: [0, 1000]}
  x.Ser: {node: s=Bioreactor.x.Ser, unit: "mM", range: [0, 1000]}
  x.Asn: {node: s=Bioreactor.x.Asn, unit: "mM", range: [0, 1000]}
  x.Pro: {node: s=Bioreactor.x.Pro, unit: "mM", range: [0, 1000]}
  x.NH4: {node: s=Bioreactor.x.NH4, unit: "mM", range: [0, 1000]}
  x.Lac: {node: s=Bioreactor.x.Lac, unit: "mM", range: [0, 1000]}
  x.Gly: {node: s=Bioreactor.x.Gly, unit: "mM", range: [0, 1000]}
  x.Cys: {node: s=Bioreactor.x.Cys, unit: "mM", range: [0, 1000]}
  x.Ala: {node: s=Bioreactor.x.Ala, unit: "mM", range: [0, 1000]}
  x.Glc: {node: s=Bioreactor.x.Glc, unit: "mM", range: [0, 1000]}
  x.Gln: {node: s=Bioreactor.x.Gln, unit: "mM", range: [0, 1000]}
  x.Glu: {node: s=Bioreactor.x.Glu, unit: "mM", range: [0, 1000]}
  x.Asp: {node: s=Bioreactor.x.Asp, unit: "mM", range: [0, 1000]}
  x.mAb: {node: s=Bioreactor.x.mAb, unit: "mM", range: [0, 1000]}
  input_source: {node: s=Bioreactor.input_source, unit: "index: certified, plan, hold, safe", range: [-1, 3]}
