"""Child processes and the graph's names: what every command that starts nodes shares."""
