"""What a capture may still believe, kept in one place and changed by no I/O: the lamps verified since the last
good check shot, those whose reading was left to a check shot, why later frames cannot be trusted, and the reason
the session stops — set once, by whichever thread finds it first; later reasons do not replace it."""
from __future__ import annotations

import threading


class Trust:
    def __init__(self):
        self._lock = threading.Lock()
        self._stop: str | None = None
        self.since_check: list[int] = []     # lamps verified since the last good check shot (the record order)
        self.owed: list[int] = []            # without periodic check shots: lamps whose reading was left to one
        self.distrust: str | None = None     # why frames from now on cannot be trusted (camera moved, files out
                                             # of step): they are stored, and marked failed with this reason

    @property
    def stop_reason(self) -> str | None:
        return self._stop

    def stop(self, reason: str) -> None:
        """The session stops for `reason`, unless it stops for an earlier one already."""
        with self._lock:
            if self._stop is None:
                self._stop = reason

    def verified(self, lamp: int, deferred: bool, periodic_checks: bool):
        """A frame passed: the next check shot vouches for it; without periodic check shots one is owed for a
        reading left in doubt."""
        self.since_check.append(lamp)
        if deferred and not periodic_checks:
            self.owed.append(lamp)

    def check_passed(self):
        self.since_check = []

    def since_doubt(self) -> tuple[int, list[int]]:
        """A motion confirmed after a reading was left in doubt: (the first lamp in doubt, the lamps verified since
        it, now suspect); the debt is settled."""
        first = self.owed[0]
        suspect = self.since_check[self.since_check.index(first):]
        self.owed = []
        return first, suspect
