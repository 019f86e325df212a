"""The recorder node's parameters: one table (read by the node and the config check)."""
from __future__ import annotations

from glyco_ros.graph_topics import U_DESIRED_TYPES
from glyco_ros.param_table import SEED, USE_SIM_TIME, Param

NODE_PARAMS = {
    "seed": SEED, "use_sim_time": USE_SIM_TIME,
    "output_dir": Param("str", "", description="bag directory to create ('' = audit_bags/audit_<UTC stamp>)"),
    "segment_max_bytes": Param("int", 0, 0, 2**62, read_only=False,
                               description="new segment past this many bytes (0 = no limit)"),
    "segment_max_seconds": Param("float", 86400.0, 0.0, 1e9, read_only=False,
                                 description="new segment after this many seconds (0 = no limit)"),
    "topics": Param("str_list", [], read_only=False, description="topics to record; empty = every topic discovered"),
    "namespace_only": Param("bool", True, read_only=False,
                            description="discover only the node's namespace (+ /parameter_events, "
                                        "/diagnostics, /clock)"),
    "hmac_key_file": Param("str", "", description="HMAC key for the hash chain (empty = plain SHA-256)"),
    "fsync_interval_s": Param("float", 0.5, 0.0, 3600.0,
                              description="fsync bag + chain at most this many seconds apart (0 = every message)"),
    "max_message_bytes": Param("int", 1 << 20, 1024, 2**31 - 1,
                               description="record a note instead of a message larger than this"),
    "queue_depth": Param("int", 1000, 1, 1_000_000,
                         description="reader history depth of every subscription (at least)"),
    "foreign_rate_budget": Param("int", 0, 0, 1_000_000,
                                 description="record at most this many messages per second of a "
                                             "foreign writer on a graph topic (0 = all; the run: 50)"),
    "u_desired_type": Param("str", U_DESIRED_TYPES[0], choices=U_DESIRED_TYPES,
                            description="the graph's type of u_desired (the run's --controller-type): "
                                        "recorded as that type, other types named as conflicts"),
    "coalesce_s": Param("float", 0.005, 0.0, 0.1, read_only=False,
                        description="after taking messages, wait this long before the next take (0 = never)"),
}
