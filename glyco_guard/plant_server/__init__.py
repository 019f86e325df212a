"""The virtual DCS: `glyco-guard plant-server` (an OPC UA server running the perfusion simulator)."""
