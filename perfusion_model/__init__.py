"""perfusion_model: the Hagrot 2019 CHO model as a peer of the simulator and the filter (plain Python + CasADi)."""
