"""The threads a capture's frames pass through after the camera: "store" (the downloaded file written and
journalled), "verify" (decoded and checked) and "record" (its linear copy, its record, the verdict acted on). Each
is a Stage: a thread taking items from its queue in order, until stopped."""
from __future__ import annotations

import queue
import threading
from typing import Callable


class Stage:
    """A thread calling handle(item) for every item put(), in order; join() waits for those put so far."""

    def __init__(self, name: str, handle: Callable[[object], None], maxsize: int = 0):
        self.items: queue.Queue = queue.Queue(maxsize=maxsize)
        self._handle = handle
        self.thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self.thread.start()

    def put(self, item):
        self.items.put(item)

    def join(self):
        self.items.join()

    def stop(self):
        """After the items put so far: end the thread."""
        self.items.put(None)
        self.thread.join()

    def _serve(self):
        while (item := self.items.get()) is not None:
            try:
                self._handle(item)
            finally:
                self.items.task_done()
        self.items.task_done()
