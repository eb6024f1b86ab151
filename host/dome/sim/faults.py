"""Fault specs for the simulated dome: NAME[:key=value,...] (see hw-sim/README.md).

Most faults are the harness's (they act on the board, the lamps, the camera's electrical side or the serial
line); `drift`, `unplug` and `late-file` are the simulated camera's, since they concern images and the USB camera
link.
"""
from __future__ import annotations

from ..camera.simulated import Drift, Unplug

HARNESS = {"misfire", "miswired", "double-flash", "late-xsync", "no-xsync", "camera-busy", "brownout", "interlock",
           "serial-noise"}
CAMERA = {"drift", "unplug", "late-file"}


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


def split(specs) -> tuple[list[str], Drift | None, Unplug | None, int | None]:
    """Harness flags, and the camera's drift, unplug and late-file faults (late-file: the shot whose file is late)."""
    harness, drift, unplug, late = [], None, None, None
    for spec in specs:
        name, p = parse(spec)
        if name == "late-file":
            late = int(p.get("frame", 0))
        elif name == "drift":
            drift = Drift(frame=int(p.get("frame", 0)), dx=p.get("dx", 0.0), dy=p.get("dy", 0.0))
        elif name == "unplug":
            unplug = Unplug(frame=int(p.get("frame", 0)), replug_s=p.get("replug_s", 2.0),
                            wedged=bool(int(p.get("wedged", 0))))
        else:
            harness.append(spec)
    return harness, drift, unplug, late
