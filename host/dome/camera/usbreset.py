"""A USB reset of a wedged camera (pyusb over libusb): the same as pulling and replugging its cable, for a camera
that is still on the bus but no longer answers PTP. Ports are named as libgphoto2 names them: "usb:BUS,ADDRESS"."""
from __future__ import annotations

import re


class UsbResetError(RuntimeError):
    """The reset could not be done; the message says why."""


def parse_port(port: str) -> tuple[int, int]:
    """libgphoto2's "usb:001,005" -> (bus 1, address 5)."""
    m = re.fullmatch(r"usb:(\d+),(\d+)", port or "")
    if not m:
        raise UsbResetError(f"port {port!r} is not a USB bus and address (usb:BUS,ADDRESS): nothing to reset")
    return int(m.group(1)), int(m.group(2))


def reset_port(port: str) -> str:
    """Reset the USB device at libgphoto2 port `port`; returns what was reset. Raises UsbResetError."""
    bus, address = parse_port(port)
    import usb.backend.libusb1
    import usb.core

    backend = usb.backend.libusb1.get_backend()
    if backend is None:
        raise UsbResetError("libusb-1.0 is not installed, so a wedged camera cannot be reset from here "
                            "(apt install libusb-1.0-0): unplug and replug its USB cable instead")
    try:
        dev = usb.core.find(bus=bus, address=address, backend=backend)
    except usb.core.USBError as exc:
        raise UsbResetError(f"cannot list the USB devices ({exc}): is /dev/bus/usb there and readable?") from None
    if dev is None:
        raise UsbResetError(f"no USB device at bus {bus} address {address}: the camera has left the bus (replug "
                            "it), or /dev/bus/usb is not visible to domed")
    try:
        dev.reset()
    except usb.core.USBError as exc:
        raise UsbResetError(f"the USB reset of bus {bus} address {address} failed ({exc}): check that domed may "
                            "write to /dev/bus/usb (udev rule in deploy/60-dome.rules), or replug the camera") from None
    return f"USB {dev.idVendor:04x}:{dev.idProduct:04x} at bus {bus} address {address}"
