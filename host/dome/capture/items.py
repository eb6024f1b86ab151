"""The values a frame takes from thread to thread in a capture (pipeline.py): downloaded, stored, checked."""
from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..controller import FrameResult
from ..verify import FrameCheck


@dataclass
class Pending:
    """A file the camera announced for a frame or check shot: downloaded once the controller is told to go on."""
    kind: str                 # "frame", "check", "bracket" or "ambient"
    result: FrameResult
    folder: str
    name: str
    shots: int = 0            # a frame: its lamp's shots so far, this one included
    after: int = 0            # a check shot: the frames its sequence shot before it
    wall_s: float = 0.0       # when its frame event came (seconds since the epoch): the ambient light's time
    which: str = ""           # an ambient frame: "start" or "end"


@dataclass
class Downloaded:
    """A downloaded file, for the store thread."""
    pending: Pending
    data: bytes

    @property
    def suffix(self) -> str:
        return Path(self.pending.name).suffix or ".jpg"


class StoredName(threading.Event):
    """A check shot's store, awaited by its comparison: set once the store is over, `name` the file stored (None:
    it was not)."""

    name: str | None = None


@dataclass
class StoredFrame:
    """A frame stored and journalled, for the verify thread."""
    result: FrameResult
    shots: int
    file: str                 # original/…
    timestamps_us: dict


@dataclass
class CheckShot:
    """A check shot on its way: compared from its bytes while the store thread stores it."""
    result: FrameResult
    data: bytes
    suffix: str
    stored: StoredName
    timestamps_us: dict
    after: int


@dataclass
class CheckedFrame:
    """A frame as the verify thread found it, for the record thread: its image and check, or why it could not be
    decoded (failure), or the error that stopped its check (error: raised again in the record thread)."""
    frame: StoredFrame
    image: np.ndarray | None = None
    check: FrameCheck | None = None
    failure: str | None = None
    error: Exception | None = None
