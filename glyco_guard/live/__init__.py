"""The operators' live view: the graph's topics over the Foxglove WebSocket protocol, read-only."""
