"""Incremental reading of the simulator's JSON-lines trace."""
from __future__ import annotations

import json
import os
from pathlib import Path


class TraceTail:
    """Reads the simulator's JSON-lines trace incrementally."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._pos = 0
        self._partial = ""
        self.restarts = 0  # how many times the trace began again (the simulator restarted)

    def new_events(self) -> list[dict]:
        if not self.path.exists():
            return []
        with open(self.path) as f:
            if os.fstat(f.fileno()).st_size < self._pos:
                # a shorter file: the simulator restarted (a replugged controller) and began a new trace
                self._pos, self._partial = 0, ""
                self.restarts += 1
            f.seek(self._pos)
            data = f.read()
            self._pos = f.tell()
        data = self._partial + data
        lines = data.split("\n")
        self._partial = lines.pop()  # an unfinished last line waits for the next read
        return [json.loads(ln) for ln in lines if ln.strip()]
