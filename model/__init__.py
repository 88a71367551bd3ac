"""Perception, Dynamics-Net, datasets, training, TorchScript export and loading, and the planner.

Imports no driver backend (only drivers.errors, drivers.config and value types).
"""
