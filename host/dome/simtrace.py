"""Incremental reading of the simulator's JSON-lines trace."""
from __future__ import annotations

import json
import os
from pathlib import Path


class TraceTail:
    """Reads the simulator's JSON-lines trace incrementally.

    The file stays open between reads, and a read with nothing new is one fstat: the simulated camera reads the
    trace on every wake-up beside the host's capture, and the open, stat, seek, read and close of each read (each
    a release and retake of the GIL) took 0.1 ms of the 0.2 ms between a camera_ready and the file's event."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._file = None
        self._pos = 0
        self._partial = b""
        self.restarts = 0  # how many times the trace began again (the simulator restarted)

    def new_events(self) -> list[dict]:
        if self._file is None:
            try:
                self._file = open(self.path, "rb", buffering=0)
            except FileNotFoundError:
                return []
        fd = self._file.fileno()
        size = os.fstat(fd).st_size
        if size < self._pos:
            # a shorter file: the simulator restarted (a replugged controller) and began a new trace in it
            self._pos, self._partial = 0, b""
            self.restarts += 1
        if size == self._pos:
            return []
        data = os.pread(fd, size - self._pos, self._pos)
        self._pos += len(data)
        lines = (self._partial + data).split(b"\n")
        self._partial = lines.pop()  # an unfinished last line waits for the next read
        return [json.loads(ln) for ln in lines if ln.strip()]

    def close(self):
        if self._file is not None:
            self._file.close()
            self._file = None
