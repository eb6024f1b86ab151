"""Fault specs for the simulated dome: NAME[:key=value,...] (see hw-sim/README.md).

Most faults are the harness's (they act on the board, the lamps, the camera's electrical side or the serial
line); `drift`, `unplug`, `late-file` and `room-light` are the simulated camera's, since they concern images and
the USB camera link.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..camera.simulated import Drift, RoomLight, Unplug

HARNESS = {"misfire", "miswired", "double-flash", "late-xsync", "no-xsync", "camera-busy", "brownout", "interlock",
           "serial-noise"}
CAMERA = {"drift", "unplug", "late-file", "room-light"}


class FaultSpecError(ValueError):
    pass


def parse(spec: str) -> tuple[str, dict[str, float]]:
    name, _, args = spec.partition(":")
    if name not in HARNESS | CAMERA:
        raise FaultSpecError(f"unknown fault {name!r}: one of {', '.join(sorted(HARNESS | CAMERA))}")
    params = {}
    for part in filter(None, args.split(",")):
        key, eq, value = part.partition("=")
        try:
            params[key] = float(value)
        except ValueError:
            raise FaultSpecError(f"fault {spec!r}: {part!r} is not key=number") from None
        if not eq:
            raise FaultSpecError(f"fault {spec!r}: {part!r} is not key=number")
    return name, params


@dataclass
class CameraFaults:
    """The simulated camera's faults: drift, unplug, the shot whose file is late, the room's light."""
    drift: Drift | None = None
    unplug: Unplug | None = None
    late_file: int | None = None
    room_light: RoomLight | None = None


def split(specs) -> tuple[list[str], CameraFaults]:
    """Harness flags, and the camera's faults."""
    harness, cam = [], CameraFaults()
    for spec in specs:
        name, p = parse(spec)
        if name == "late-file":
            cam.late_file = int(p.get("frame", 0))
        elif name == "drift":
            cam.drift = Drift(frame=int(p.get("frame", 0)), dx=p.get("dx", 0.0), dy=p.get("dy", 0.0))
        elif name == "unplug":
            cam.unplug = Unplug(frame=int(p.get("frame", 0)), replug_s=p.get("replug_s", 2.0),
                                wedged=bool(int(p.get("wedged", 0))))
        elif name == "room-light":
            cam.room_light = RoomLight(share=p.get("share", 0.0), end=p.get("end"), shots=int(p.get("shots", 64)))
        else:
            harness.append(spec)
    return harness, cam
