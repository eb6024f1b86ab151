"""Finding and (re)opening the dome controller's serial port: a fixed path, or a USB serial device found by its
vendor/product id and confirmed by the identity handshake (which also tells two domes on one computer apart)."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from .protocol import Link, LinkError

log = logging.getLogger(__name__)

BAUD = 500000
# USB serial bridges of ATmega2560 boards (the controller's class of board), tried by "usb" without an id.
KNOWN_BOARDS = {(0x2341, 0x0042): "Arduino Mega 2560", (0x2341, 0x0010): "Arduino Mega 2560 (first revision)",
                (0x2A03, 0x0042): "Arduino Mega 2560 (arduino.org)", (0x1A86, 0x7523): "CH340 (Mega 2560 clones)",
                (0x0403, 0x6001): "FTDI FT232R"}


class PortError(LinkError):
    """No controller could be opened; the message says what was found and what to check."""


@dataclass(frozen=True)
class PortSpec:
    """Where the controller is: `path` (a device or a stable udev link such as /dev/dome), or a USB id
    (`vid`, `pid`, optional `serial` number); `board_id` (from the config) picks one dome among several."""
    path: str | None = None
    vid: int | None = None
    pid: int | None = None
    serial: str | None = None
    board_id: int | None = None

    @classmethod
    def parse(cls, text: str, board_id: int | None = None) -> "PortSpec":
        """"/dev/dome", "usb" (any known board), "usb:2341:0042" or "usb:2341:0042:SERIALNUMBER" (hex ids)."""
        text = text.strip()
        if not text.startswith("usb"):
            if not text:
                raise PortError("the controller port is empty: set [controller] port in domed.toml")
            return cls(path=text, board_id=board_id)
        parts = text.split(":")
        if parts[0] != "usb" or len(parts) not in (1, 3, 4):
            raise PortError(f"controller port {text!r}: write usb, usb:VID:PID or usb:VID:PID:SERIAL "
                            "(ids in hex, as lsusb shows them)")
        if len(parts) == 1:
            return cls(board_id=board_id)
        try:
            vid, pid = int(parts[1], 16), int(parts[2], 16)
        except ValueError:
            raise PortError(f"controller port {text!r}: the vendor and product ids are hex numbers, "
                            "e.g. usb:2341:0042") from None
        return cls(vid=vid, pid=pid, serial=parts[3] if len(parts) == 4 else None, board_id=board_id)

    def describe(self) -> str:
        if self.path:
            return self.path
        if self.vid is None:
            return "a USB serial device of a known controller board"
        return f"USB {self.vid:04x}:{self.pid:04x}" + (f" serial {self.serial}" if self.serial else "")

    def matches(self, info) -> bool:
        """Whether a pyserial ListPortInfo is a candidate."""
        if info.vid is None or info.pid is None:
            return False
        if self.vid is None:
            return (info.vid, info.pid) in KNOWN_BOARDS
        return (info.vid, info.pid) == (self.vid, self.pid) and (self.serial is None or info.serial_number == self.serial)


def _comports():
    from serial.tools import list_ports

    return list_ports.comports()


def candidates(spec: PortSpec, comports=_comports) -> list[str]:
    """The device paths that may be the controller, in a stable order. comports: pyserial's lister (a
    parameter so that tests can describe USB devices this machine does not have)."""
    if spec.path:
        return [spec.path]
    return sorted(p.device for p in comports() if spec.matches(p))


def open_controller(spec: PortSpec, *, comports=_comports, baud: int = BAUD, probe_timeout: float = 0.25,
                    probe_retries: int = 3, **link_options) -> tuple[Link, dict, str]:
    """Open the controller: every candidate port in turn, the first whose IDENTIFY answers in our protocol (and
    carries the configured board id) wins. Returns (open Link, identity, device path); raises PortError."""
    import serial

    reply_timeout = link_options.pop("reply_timeout", 0.25)    # what the link uses once the controller is found
    retries = link_options.pop("retries", 12)
    found = candidates(spec, comports)
    if not found:
        seen = [f"{p.device} ({p.vid:04x}:{p.pid:04x} {p.description})" for p in comports() if p.vid is not None]
        raise PortError(f"no serial port for {spec.describe()}: is the controller plugged in and powered? "
                        + (f"USB serial devices present: {', '.join(seen)}" if seen else
                           "no USB serial device is present") + " — or set [controller] port to its path")
    tried = []
    for dev in found:
        try:
            port = serial.Serial(dev, baud, timeout=0.05)
        except (OSError, serial.SerialException) as exc:
            tried.append(f"{dev}: cannot open ({exc})")
            continue
        # Probing: a short patience per port, so a wrong device costs a second, not the full retry budget.
        link = Link(port, reply_timeout=probe_timeout, retries=probe_retries, **link_options)
        try:
            ident = link.open()
        except LinkError as exc:
            link.close()
            port.close()
            tried.append(f"{dev}: {exc}")
            continue
        if spec.board_id is not None and ident["board_id"] != spec.board_id:
            link.close()
            port.close()
            tried.append(f"{dev}: a dome controller, but board id {ident['board_id']} (configured: {spec.board_id})")
            continue
        link.reply_timeout, link.retries = reply_timeout, retries
        return link, ident, dev
    raise PortError(f"no dome controller answered on {spec.describe()}: " + "; ".join(tried))


def reopen(spec: PortSpec, *, timeout: float, comports=_comports, interval: float = 0.5,
           **link_options) -> tuple[Link, dict, str]:
    """Open the controller again after its port went away (a USB replug, a power cycle), trying until `timeout`
    seconds have passed: a replugged board re-enumerates, possibly under another name, after a second or two."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return open_controller(spec, comports=comports, **link_options)
        except PortError as exc:
            if time.monotonic() + interval > deadline:
                raise PortError(f"the controller's port went away and did not come back within {timeout:.0f} s "
                                f"({exc})") from None
            log.info("waiting for the controller to come back: %s", exc)
            time.sleep(interval)
