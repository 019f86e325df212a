"""`glyco-guard run` and `serve`: the scenario over ROS 2, its supervisor node, and what a run writes."""
