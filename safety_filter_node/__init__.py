"""safety_filter_node."""
