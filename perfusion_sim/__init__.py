"""perfusion_sim."""
