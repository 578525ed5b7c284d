"""Simulation: the synthetic D455 renderer, scenarios and the kinematic PX4-like vehicle."""
