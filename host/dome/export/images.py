"""The images of one export written together, strip by strip: each an 8-bit file (fit.strips.MapWriter), with a
Deep Zoom pyramid beside it when asked (dzi.py), two images encoded at a time (OpenImageIO encodes without the
GIL; each image's rows stay in order); all committed together, or all discarded on a failure."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ..fit.strips import MapWriter
from .dzi import DziWriter


@dataclass(frozen=True)
class Image:
    file: str                      # its name in the export's folder (the suffix chooses the format)
    channels: int
    attributes: dict | None = None
    tiles: bool = True             # a Deep Zoom pyramid beside it, when the export has tiles


class StripImages:
    """`with StripImages(out, {name: Image}, width, height, tiles) as w: w.write({name: rows}) …`"""

    def __init__(self, out: Path, images: dict[str, Image], width: int, height: int, tiles: bool = False):
        out = Path(out)
        names = {1: ["Y"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}
        self.writers = {k: MapWriter(out / im.file, width, height, names[im.channels], "uint8", im.attributes)
                        for k, im in images.items()}
        self.pyramids = {k: DziWriter(out / Path(im.file).stem, width, height)
                         for k, im in images.items() if tiles and im.tiles}
        self.pool = ThreadPoolExecutor(2)

    def write(self, rows: dict):
        """The next rows of every image, {name: (r, W, C) values in [0, 1] as they are to be stored}."""
        def one(k):
            self.writers[k].write(rows[k])
            if k in self.pyramids:
                self.pyramids[k].write(rows[k])
        list(self.pool.map(one, rows))

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        try:
            if kind is None:
                for w in self.writers.values():
                    w.commit()
                for p in self.pyramids.values():
                    p.close()
            else:
                for w in self.writers.values():
                    w.discard()
                for p in self.pyramids.values():
                    p.abandon()
        finally:
            self.pool.shutdown()
