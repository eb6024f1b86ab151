"""The camera interface the daemon uses: event-driven (file added, capture complete), never fixed sleeps."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass


class CameraError(RuntimeError):
    pass


class CameraUnplugged(CameraError):
    """The camera went away (USB unplugged, powered off). Re-open it when it is back."""


@dataclass
class CameraEvent:
    kind: str          # "file_added", "capture_complete" or "timeout" (wait_for_event raises on unplug)
    folder: str = ""
    name: str = ""


@dataclass(frozen=True)
class Setting:
    """One of the camera's settings, as its own widget tree has it (gphoto2's, or the simulated camera's)."""
    name: str                       # its path, "section/name" (gphoto2's config path)
    label: str
    kind: str                       # "text", "range", "toggle", "choice" or "date"
    value: object
    choices: tuple = ()             # "choice": the values it takes
    range: tuple | None = None      # "range": (min, max, step)
    readonly: bool = False

    def as_dict(self) -> dict:
        d = asdict(self)
        d["choices"] = list(self.choices)
        return d

    def check(self, value) -> object:
        """The value as the camera takes it, or CameraError naming the setting and what it allows."""
        if self.readonly:
            raise CameraError(f"{self.name} is read-only on this camera")
        if self.kind == "choice":
            for c in self.choices:
                if str(value) == str(c):
                    return c
            raise CameraError(f"{self.name} = {value!r}: one of {', '.join(map(str, self.choices))}")
        if self.kind in ("range", "toggle", "date"):
            lo, hi, _ = self.range if self.kind == "range" else (0, 1, 1) if self.kind == "toggle" else (0, 2**31, 1)
            try:
                v = float(value)
            except (TypeError, ValueError):
                v = float("nan")
            if not lo <= v <= hi:
                raise CameraError(f"{self.name} = {value!r}: a number from {lo:g} to {hi:g}")
            return int(v) if self.kind != "range" else v
        return str(value)


def resolve(settings: list[Setting], values: dict) -> dict[str, object]:
    """{path: checked value} for {name or path: value}: a name may be a setting's path or its last part when only
    one setting has it. Every value is checked before any is applied: a bad one changes nothing."""
    by_path = {s.name: s for s in settings}
    by_leaf: dict[str, list[Setting]] = {}
    for s in settings:
        by_leaf.setdefault(s.name.rsplit("/", 1)[-1], []).append(s)
    out = {}
    for key, value in values.items():
        s = by_path.get(key)
        if s is None:
            found = by_leaf.get(key, [])
            if len(found) > 1:
                raise CameraError(f"{key!r} is ambiguous: {', '.join(x.name for x in found)}")
            if not found:
                raise CameraError(f"no setting {key!r} on this camera (`dome camera get` lists them)")
            s = found[0]
        out[s.name] = s.check(value)
    return out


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

    def settings(self) -> list[Setting]:
        """Every setting the camera has, with its value, choices or range."""
        raise CameraError(f"the {self.name} camera has no settings the host can read")

    def apply_settings(self, values: dict) -> dict[str, object]:
        """Set {name or path: value} (resolve(): all checked first); returns {path: value} of those set, as the
        camera reports them after."""
        raise CameraError(f"the {self.name} camera has no settings the host can set")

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


# The settings a status line shows, by their name in the configuration (the last part of a libgphoto2 path),
# in this order: what an operator checks before a shot. The full configuration goes into the session record.
STATUS_SETTINGS = ("cameramodel", "model", "manufacturer", "serialnumber", "batterylevel", "capturetarget",
                   "imageformat", "iso", "shutterspeed", "f-number", "aperture", "whitebalance", "focusmode",
                   "profile", "format")


def config_summary(config: dict) -> dict:
    """{name: value} of the STATUS_SETTINGS a configuration ({"section/name": value}, as Camera.config gives it)
    has, and `settings`: how many it has in all."""
    leaf = {}
    for path, value in config.items():
        leaf.setdefault(path.rsplit("/", 1)[-1], value)
    out = {name: leaf[name] for name in STATUS_SETTINGS if name in leaf}
    out["settings"] = sum(1 for k in config if k != "summary")
    return out
