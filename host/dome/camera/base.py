"""The camera interface the daemon uses: event-driven (file added, capture complete), never fixed sleeps."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass


class CameraError(RuntimeError):
    pass


class CameraUnplugged(CameraError):
    """The camera went away (USB unplugged, powered off). Re-open it when it is back."""


@dataclass
class CameraEvent:
    kind: str          # "file_added", "capture_complete" or "timeout" (wait_for_event raises on unplug)
    folder: str = ""
    name: str = ""


class Camera(ABC):
    """One camera. Images are announced by "file_added" events and fetched with download()."""

    name: str = "camera"

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def trigger(self) -> None:
        """Release the shutter from the host (host-triggered sequences)."""

    @abstractmethod
    def wait_for_event(self, timeout: float) -> CameraEvent:
        """The next event, or kind "timeout" after `timeout` seconds. Raises CameraUnplugged."""

    @abstractmethod
    def download(self, folder: str, name: str) -> bytes: ...

    def delete(self, folder: str, name: str) -> None:  # optional: not every camera can
        pass

    def config(self) -> dict:
        """The camera's full configuration, for the session record."""
        return {}

    def preview(self) -> bytes:
        """One live-view frame, as the camera's JPEG. Raises CameraError when the camera has no live view."""
        raise CameraError(f"the {self.name} camera has no live view")

    def reset_usb(self) -> str | None:
        """Reset the camera's USB connection (a wedged camera: on the bus, not answering); returns what was reset,
        None when this camera cannot be reset. Raises CameraError when the reset fails."""
        return None

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
