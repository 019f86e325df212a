"""margin_adaptor_node."""
