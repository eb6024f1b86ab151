"""A USB HID foot switch or pedal: its configuration ([footswitch] in domed.toml), its input reports decoded into
presses of named buttons or keys, and the device, opened through hidapi (or anything with the same read/close,
such as the replaying device of the tests: this machine has no virtual HID device). docs/footswitch.md."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol

ACTIONS = {"next": "start the next session waiting in the queue (queue.next)",
           "light": "the modelling light on, or off if it is on (modlight.set)",
           "abort": "stop the running session (session.abort)"}
REPORTS = ("buttons", "keyboard")

# The HID keyboard page's usages (HID Usage Tables, section 10) of the keys foot switches are set to send.
KEY_USAGES: dict[str, int] = {
    **{chr(ord("a") + i): 0x04 + i for i in range(26)},
    **{str(i): 0x1E + i - 1 for i in range(1, 10)}, "0": 0x27,
    "enter": 0x28, "escape": 0x29, "backspace": 0x2A, "tab": 0x2B, "space": 0x2C,
    **{f"f{i}": 0x3A + i - 1 for i in range(1, 13)}, **{f"f{i}": 0x68 + i - 13 for i in range(13, 25)},
    "pageup": 0x4B, "pagedown": 0x4E, "right": 0x4F, "left": 0x50, "down": 0x51, "up": 0x52,
}
# The modifier byte's bits (byte 0 of a boot-protocol keyboard report).
MODIFIERS = {"lctrl": 0, "lshift": 1, "lalt": 2, "lmeta": 3, "rctrl": 4, "rshift": 5, "ralt": 6, "rmeta": 7}
MAX_BUTTONS = 32


class FootswitchError(RuntimeError):
    """The foot switch cannot be used as configured; the message says why and what to do."""


@dataclass
class FootswitchConfig:
    device: str = ""                      # "VID:PID" or "VID:PID:SERIAL", hex (`dome footswitch list`)
    report: str = "buttons"               # "buttons": a bitmask, button 1 = bit 0 of byte `offset`;
                                          # "keyboard": boot-protocol keyboard reports (modifiers, 0, six keys)
    offset: int = 0                       # where the report proper starts (1 for a report ID before it)
    actions: dict = field(default_factory=dict)    # button number or key name -> an action of ACTIONS
    light_level: int = 100                # the modelling light's level the "light" action sets, %
    reopen_s: float = 2.0                 # a pedal unplugged: how often to try it again

    @classmethod
    def from_dict(cls, d: dict) -> "FootswitchConfig":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown [footswitch] key(s): {', '.join(sorted(unknown))}")
        cfg = cls(**d)
        cfg.vid_pid()
        if cfg.report not in REPORTS:
            raise ValueError(f"[footswitch] report = {cfg.report!r}: one of {', '.join(REPORTS)}")
        if not isinstance(cfg.offset, int) or isinstance(cfg.offset, bool) or not 0 <= cfg.offset <= 8:
            raise ValueError("[footswitch] offset: the bytes before the report proper, 0..8 (1 for a report ID)")
        if not isinstance(cfg.light_level, int) or isinstance(cfg.light_level, bool) or not 1 <= cfg.light_level <= 100:
            raise ValueError("[footswitch] light_level: 1..100 (%)")
        if not isinstance(cfg.reopen_s, (int, float)) or isinstance(cfg.reopen_s, bool) or cfg.reopen_s <= 0:
            raise ValueError("[footswitch] reopen_s: seconds, more than 0")
        if not cfg.actions:
            raise ValueError("[footswitch.actions] is empty: map a button or key to one of "
                             + ", ".join(ACTIONS) + " (e.g. 1 = \"next\")")
        for name, action in cfg.actions.items():
            if action not in ACTIONS:
                raise ValueError(f"[footswitch.actions] {name} = {action!r}: one of {', '.join(ACTIONS)}")
            cfg.input_name(name)
        return cfg

    def vid_pid(self) -> tuple[int, int, str | None]:
        parts = str(self.device).split(":")
        try:
            if len(parts) not in (2, 3) or not all(len(p) == 4 for p in parts[:2]):
                raise ValueError
            return int(parts[0], 16), int(parts[1], 16), (parts[2] if len(parts) == 3 and parts[2] else None)
        except ValueError:
            raise ValueError(f"[footswitch] device = {self.device!r}: give VID:PID in hex, e.g. \"05f3:00ff\" "
                             "(`dome footswitch list` shows them)") from None

    def input_name(self, name) -> str:
        """A key of [footswitch.actions] as the decoder names inputs; ValueError naming what is allowed."""
        name = str(name).lower()
        if self.report == "buttons":
            if not name.isdigit() or not 1 <= int(name) <= MAX_BUTTONS:
                raise ValueError(f"[footswitch.actions] {name}: a button number 1..{MAX_BUTTONS} "
                                 "(report = \"buttons\")")
            return name
        if name not in KEY_USAGES and name not in MODIFIERS:
            raise ValueError(f"[footswitch.actions] {name}: a key name (a-z, 0-9, f1-f24, space, enter, tab, "
                             "escape, backspace, up, down, left, right, pageup, pagedown, lctrl, lshift, lalt, ...)")
        return name

    def action_of(self) -> dict[str, str]:
        return {self.input_name(k): v for k, v in self.actions.items()}


_KEY_NAMES = {v: k for k, v in KEY_USAGES.items()}


def inputs_down(report: bytes | list[int], kind: str, offset: int = 0) -> set[str]:
    """The names of the buttons or keys one input report shows held: {"1", "3"} for buttons (bit 0 of the first
    byte is button 1), {"b", "lshift"} for a keyboard report. Keys with no name here read "usage-0xNN"."""
    data = bytes(report)[offset:]
    if kind == "buttons":
        return {str(8 * i + bit + 1) for i, byte in enumerate(data[:MAX_BUTTONS // 8]) for bit in range(8)
                if byte >> bit & 1}
    if not data:
        return set()
    held = {name for name, bit in MODIFIERS.items() if data[0] >> bit & 1}
    for usage in data[2:8]:
        if usage > 3:                     # 0: none; 1-3: the keyboard's error codes (rollover), not keys
            held.add(_KEY_NAMES.get(usage, f"usage-0x{usage:02x}"))
    return held


class PressTracker:
    """Input reports in, presses out: an input counts once when it goes down, however long it is held."""

    def __init__(self, kind: str, offset: int = 0):
        self.kind, self.offset, self.down = kind, offset, set()

    def feed(self, report) -> list[str]:
        now = inputs_down(report, self.kind, self.offset)
        pressed = sorted(now - self.down)
        self.down = now
        return pressed


class HidDevice(Protocol):
    """What the daemon needs of a HID device (hidapi's `hid.device` has it)."""

    def read(self, max_length: int, timeout_ms: int = 0) -> list[int]: ...

    def close(self) -> None: ...


def open_hidapi(cfg: FootswitchConfig) -> HidDevice:
    """The configured device through hidapi (its libusb backend); FootswitchError saying what to do."""
    import hid

    vid, pid, serial = cfg.vid_pid()
    dev = hid.device()
    try:
        dev.open(vid, pid, serial)
    except OSError:
        seen = [d for d in hid.enumerate(vid, pid)]
        if seen:
            raise FootswitchError(f"the foot switch {cfg.device} is plugged in but cannot be opened: permission "
                                  "denied? Install the udev rule in docs/footswitch.md and plug it in again") from None
        raise FootswitchError(f"no foot switch {cfg.device} is plugged in (`dome footswitch list` shows the HID "
                              "devices there are)") from None
    return dev


def list_devices() -> list[dict]:
    """Every HID device hidapi sees: {device (VID:PID), product, manufacturer, serial, usage_page, usage}."""
    import hid

    return [{"device": f"{d['vendor_id']:04x}:{d['product_id']:04x}", "product": d.get("product_string") or "",
             "manufacturer": d.get("manufacturer_string") or "", "serial": d.get("serial_number") or "",
             "usage_page": d.get("usage_page", 0), "usage": d.get("usage", 0)} for d in hid.enumerate()]


# ---------------------------------------------------------------------------------------------- recordings
@dataclass
class Report:
    """One input report as recorded: seconds since the recording began, and its bytes."""

    t: float
    data: bytes

    def as_line(self) -> str:
        return json.dumps({"t": round(self.t, 4), "hex": self.data.hex()})


def read_recording(path: str | Path) -> list[Report]:
    """The reports of a recording (`dome footswitch watch --record FILE`: one JSON object per line)."""
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            rec = json.loads(line)
            out.append(Report(float(rec["t"]), bytes.fromhex(rec["hex"])))
        except (ValueError, KeyError, TypeError):
            raise ValueError(f"{path}:{n}: not a recorded report ({{\"t\": seconds, \"hex\": \"0200...\"}})") from None
    return out


def record(dev: HidDevice, on_report: Callable[[Report], None], seconds: float, size: int = 64):
    """Read reports from `dev` for `seconds`, each passed to on_report with its time."""
    start = time.monotonic()
    while (left := seconds - (time.monotonic() - start)) > 0:
        data = dev.read(size, max(1, int(min(left, 0.2) * 1000)))
        if data:
            on_report(Report(time.monotonic() - start, bytes(data)))
