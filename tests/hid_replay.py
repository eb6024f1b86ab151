"""A HID device behind hidapi's interface (read, close) that replays recorded input reports, for the foot switch's
tests: this machine has no virtual HID device (no /dev/uhid), so no real pedal can be made to appear here."""
from __future__ import annotations

import threading
import time
from collections import deque

from dome.footswitch import FootswitchError, Report


class ReplayingHid:
    """Reports are played when the test says (`play`), each at its recorded time after the first. `unplug()` makes
    the next read fail as hidapi's does for a device gone, and opening fail until `plug()`."""

    def __init__(self):
        self._due: deque[tuple[float, bytes]] = deque()
        self._cv = threading.Condition()
        self.plugged, self.opened, self.closed = True, 0, 0

    def play(self, reports: list[Report]):
        start = time.monotonic() - reports[0].t
        with self._cv:
            self._due.extend((start + r.t, r.data) for r in reports)
            self._cv.notify_all()

    def unplug(self):
        with self._cv:
            self.plugged = False
            self._cv.notify_all()

    def plug(self):
        self.plugged = True

    def opener(self, cfg):
        if not self.plugged:
            raise FootswitchError(f"no foot switch {cfg.device} is plugged in")
        self.opened += 1
        return self

    # hidapi's interface
    def read(self, max_length: int, timeout_ms: int = 0) -> list[int]:
        deadline = time.monotonic() + timeout_ms / 1000
        with self._cv:
            while True:
                if not self.plugged:
                    raise OSError("read error")
                now = time.monotonic()
                if self._due and self._due[0][0] <= now:
                    return list(self._due.popleft()[1][:max_length])
                wake = min(deadline, self._due[0][0]) if self._due else deadline
                if now >= deadline:
                    return []
                self._cv.wait(wake - now)

    def close(self):
        self.closed += 1
