"""Planar geometry shared by converters, raster, simulator and metrics."""

from mdnex.geometry.se2 import from_local, to_local, wrap_angle, yaw_from_quaternion

__all__ = ["from_local", "to_local", "wrap_angle", "yaw_from_quaternion"]
