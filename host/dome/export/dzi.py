"""Deep Zoom pyramids (DZI) written from rows as they come, so that an image of any size is tiled in the memory of a
few tile rows per level: `NAME.dzi` and `NAME_files/LEVEL/COL_ROW.jpg`.

The layout is Microsoft's Deep Zoom (as OpenSeadragon reads it, and OpenLIME's `deepzoom1px` layout): level L is
the image scaled by 2^(L - max) with max = ceil(log2(max(width, height))), sizes rounded up, down to 1 x 1 at
level 0; each level cut into TileSize squares from the top left, each tile holding `Overlap` more pixels on every
side that has a neighbour. A level is the one above averaged over 2 x 2 pixels (an odd last row or column alone).
Tiles are written without fsync (thousands of them); the `.dzi` is written last, atomically, and a viewer that
finds it finds every tile."""
from __future__ import annotations

import math
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .. import stack as st
from ..atomic import atomic_write_bytes

TILE, OVERLAP = 256, 1


def dzi_levels(width: int, height: int) -> list[tuple[int, int]]:
    """[(w, h)] of levels 0 .. max."""
    top = max(0, math.ceil(math.log2(max(width, height)))) if max(width, height) > 1 else 0
    return [(math.ceil(width / 2 ** (top - lv)), math.ceil(height / 2 ** (top - lv))) for lv in range(top + 1)]


class _Level:
    """One level: buffers rows, writes each row of tiles once its last row (with the overlap) has come, and passes
    2 x 2 means of its rows to the level below."""

    def __init__(self, folder: Path, level: int, width: int, height: int, below: _Level | None, fmt: str,
                 attributes: dict, writes: _Writes):
        self.folder, self.level, self.width, self.height, self.below = folder, level, width, height, below
        self.fmt, self.attributes, self.writes = fmt, attributes, writes
        self.rows: list[np.ndarray] = []       # buffered rows, the first being image row `first`
        self.first = 0
        self.received = 0
        self.next_tile_row = 0
        self.pending: np.ndarray | None = None  # an odd row waiting for its pair
        (folder / str(level)).mkdir(parents=True, exist_ok=True)

    def push(self, rows: np.ndarray):
        self.rows.extend(rows)
        self.received += len(rows)
        self._write_ready()
        if self.below is not None:
            if self.pending is not None:
                rows = np.concatenate([self.pending[None], rows])
                self.pending = None
            if len(rows) % 2:
                self.pending, rows = rows[-1], rows[:-1]
            if len(rows):
                self.below.push(_halve(rows))

    def finish(self):
        self._write_ready(final=True)
        if self.below is not None:
            if self.pending is not None:
                self.below.push(_halve(self.pending[None]))
                self.pending = None
            self.below.finish()

    def _write_ready(self, final: bool = False):
        while self.next_tile_row * TILE < self.height:
            tr = self.next_tile_row
            y0, y1 = max(0, tr * TILE - OVERLAP), min(self.height, (tr + 1) * TILE + OVERLAP)
            if self.received < y1 and not final:
                return
            band = np.stack(self.rows[y0 - self.first:y1 - self.first])
            for tc in range(math.ceil(self.width / TILE)):
                x0, x1 = max(0, tc * TILE - OVERLAP), min(self.width, (tc + 1) * TILE + OVERLAP)
                self.writes.submit(self.folder / str(self.level) / f"{tc}_{tr}.{self.fmt}", band[:, x0:x1],
                                   self.attributes)
            self.next_tile_row += 1
            keep = (tr + 1) * TILE - OVERLAP         # the next tile row's first row
            del self.rows[:max(0, keep - self.first)]
            self.first = max(self.first, keep)


class _Writes:
    """Tiles encoded and written on two threads (OpenImageIO encodes without the GIL), a bounded number queued."""

    def __init__(self, threads: int = 2, queued: int = 64):
        self.pool = ThreadPoolExecutor(threads)
        self.pending: deque = deque()
        self.queued = queued

    def submit(self, path: Path, pixels: np.ndarray, attributes: dict):
        self.pending.append(self.pool.submit(st.write_image, path, pixels, "uint8", attributes, False))
        while len(self.pending) > self.queued:
            self.pending.popleft().result()

    def close(self):
        try:
            while self.pending:
                self.pending.popleft().result()
        finally:
            self.pool.shutdown()


def _halve(rows: np.ndarray) -> np.ndarray:
    """(2r or 1, w, C) rows -> (r or 1, ceil(w / 2), C): means of 2 x 2 pixels (of 2 x 1 at an odd edge)."""
    if len(rows) >= 2:
        rows = (rows[0::2] + rows[1::2]) * np.float32(0.5)
    if rows.shape[1] % 2:
        rows = np.concatenate([rows, rows[:, -1:]], axis=1)
    return (rows[:, 0::2] + rows[:, 1::2]) * np.float32(0.5)


class DziWriter:
    """`DziWriter(path_without_suffix, width, height)`: `write(rows)` the image's rows in order ((r, W, C) values in
    [0, 1], sRGB-encoded or as they are to be stored), then `close()`, which writes NAME.dzi."""

    def __init__(self, base: Path, width: int, height: int, quality: int = 95):
        self.base, self.width, self.height = Path(base), width, height
        self.files = self.base.with_name(self.base.name + "_files")
        attributes = {"Compression": f"jpeg:{quality}", "jpeg:subsampling": "4:4:4"}
        self.writes = _Writes()
        below = None
        for lv, (w, h) in enumerate(dzi_levels(width, height)):
            below = _Level(self.files, lv, w, h, below, "jpg", attributes, self.writes)
        self.top = below

    def write(self, rows: np.ndarray):
        rows = np.asarray(rows, dtype=np.float32)
        self.top.push(rows if rows.ndim == 3 else rows[..., None])

    def abandon(self):
        """Stop after a failure: the tiles queued are written, no .dzi (a viewer finds no pyramid)."""
        self.writes.close()

    def close(self) -> Path:
        try:
            self.top.finish()
        finally:
            self.writes.close()
        path = self.base.with_name(self.base.name + ".dzi")
        atomic_write_bytes(path, (
            '<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<Image xmlns="http://schemas.microsoft.com/deepzoom/2008" Format="jpg" Overlap="{OVERLAP}" '
            f'TileSize="{TILE}">\n  <Size Width="{self.width}" Height="{self.height}"/>\n</Image>\n').encode())
        return path
