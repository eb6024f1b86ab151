"""A capture's writes to its session's journal and its events to the caller, in order: journal lines written beside
the link (a sequence's, the run's state: fsyncs of 3-20 ms) go in a thread of their own, one after the other, and
every other journal write waits for them first. A full or failing disk stops the session with a plain reason."""
from __future__ import annotations

import threading
from typing import Callable

from .. import events
from ..session import Session
from .trust import Trust


class Outbox:
    def __init__(self, session: Session, on_event: Callable[[dict], None], trust: Trust):
        self.session, self.on_event, self.trust = session, on_event, trust
        self._writer: threading.Thread | None = None

    def emit(self, ev: str, **fields):
        event = {"ev": ev, "session": self.session.id, **fields}
        if events.strict():
            events.check(event)          # (every event is declared in events.toml)
        self.on_event(event)

    def beside(self, write: Callable[[], None]):
        """Run `write` in a thread, after the one started before it, while the caller goes on over the link. Every
        other journal write of the run waits for them first (writes_done), so the journal keeps its order, and
        nothing stored is journalled before the state and sequence it belongs to."""
        before = self._writer

        def in_turn():
            if before is not None:
                before.join()
            write()

        self._writer = threading.Thread(target=in_turn, name="journal", daemon=True)
        self._writer.start()

    def writes_done(self):
        """Wait for the journal writes started beside the link."""
        writer = self._writer
        if writer is not None:
            writer.join()
            self._writer = None

    def note(self, ev: str, **fields):
        """Journal what happened (a fault, a failed frame, a discarded file), after the writes beside the link. A
        full or failing disk stops the session, saying so, rather than crashing it: what is journalled already
        stands, and a frame whose failure could not be written down is simply missing on resume, and shot again."""
        self.writes_done()
        self.journal(ev, **fields)

    def journal(self, ev: str, **fields):
        """note's write, alone."""
        try:
            self.session.journal(ev, **fields)
        except OSError as exc:
            self.trust.stop(self.disk_reason("write the session's journal", exc))

    def disk_reason(self, what: str, exc: Exception) -> str:
        """The operator's reason for a session stopped by a write that failed (`what`: "store lamp 12", ...)."""
        why = getattr(exc, "strerror", None) or str(exc)
        return (f"cannot {what} in {self.session.root}: {why} — free space on that disk (or check it), "
                "then `dome resume`; every frame stored before is intact")
