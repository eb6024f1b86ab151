"""Lamp-centroid calibration from chrome-sphere captures (spheres, highlights, ray intersection, the calibration
file); see calibration/README.md."""
from .calibrate import Calibration, calibrate, load_calibration, merge, write_calibration

__all__ = ["Calibration", "calibrate", "load_calibration", "merge", "write_calibration"]
