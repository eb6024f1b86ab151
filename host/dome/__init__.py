"""Instrument control for photometric-stereo illumination domes."""

__version__ = "0.1.0"
