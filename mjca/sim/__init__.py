"""Simulation around the pipeline: depth rendering of robot scenes (Open3D ray casting)."""

from .render import DepthRenderer, robot_meshes_base

__all__ = ["DepthRenderer", "robot_meshes_base"]
