"""Cameras behind one interface: the simulated dome's camera now, python-gphoto2 for real ones."""

from .base import Camera, CameraError, CameraEvent, CameraUnplugged

__all__ = ["Camera", "CameraError", "CameraEvent", "CameraUnplugged"]
