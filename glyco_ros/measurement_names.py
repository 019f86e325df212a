"""The measurement's entry names (plain Python: the OPC UA tag map checks them without ROS)."""
from __future__ import annotations

from perfusion_model.reactor import STATE_NAMES

SCALARS = ("sample", "t_min", "q_glc", "p_g0", "q_glc_nominal", "p_g0_true", "mu", "u_applied",
           "delay_min", "disturbance_scale", "input_source")
INPUT_SOURCES = ("certified", "plan", "hold", "safe")
NAMES = list(SCALARS) + [f"x.{s}" for s in STATE_NAMES]
