"""Experiments that run the agents against the simulator."""
