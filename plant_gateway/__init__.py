"""plant_gateway."""
