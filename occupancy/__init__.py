"""Obstacle state and avoidance (paper section V). Pure: depth frames, estimates and commands in,
probabilities and commands out; no I/O, no clock."""
