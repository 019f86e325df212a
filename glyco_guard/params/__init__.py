"""The parameter files: reading, checking, the node-only parameter table, the scenario's events."""
