"""fte_pipeline: Feasible Trajectory Expansion, an open data engine for driving VLA models."""

__version__ = "0.1.0"
