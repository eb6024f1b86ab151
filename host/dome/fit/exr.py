"""Uncompressed float scanline OpenEXR files written strip by strip with numpy: the fit's default map format.

Why not OpenImageIO here, which writes every other file of the fit and reads these: OpenEXR's uncompressed write
path copies a value at a time through its frame-buffer slices and runs its line-buffer machinery per scanline,
0.33 s of CPU for a 3-channel 10 MP map (0.18 s for one channel), 4.4 s for the fit's 18 maps, on the cores the
kernels run on; a TIFF of the same floats costs 0.05 s. An uncompressed scanline file is a header, a table of
chunk offsets known in advance (every chunk is one scanline of fixed size), and the rows, channels in name order:
written here as whole strips (about 0.02 s per map). Compressed maps (FitParams.map_compression) still go through
OpenImageIO, and every map is read back through it (tests).

Layout (OpenEXR file format, version 2, single-part scanline): magic 20000630, version 2 with no flags; the header's
attributes (name, type, size, value), ending in a zero byte; one uint64 offset per scanline; then per scanline
its y (int32), its data size (int32), and each channel's W float32 values in turn. Little-endian throughout.
"""
from __future__ import annotations

import struct

import numpy as np

MAGIC = 20000630
_FLOAT = 2              # OpenEXR pixel type FLOAT
_NO_COMPRESSION = 0
_INCREASING_Y = 0


def _attribute(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def header(width: int, height: int, channels: list[str], attributes: dict[str, str] | None = None) -> bytes:
    """The file up to the offset table: magic, version and the header attributes. channels: in the file's order,
    which the format requires to be sorted by name. attributes: extra string attributes (name -> text)."""
    chlist = b"".join(c.encode() + b"\0" + struct.pack("<iB3xii", _FLOAT, 0, 1, 1) for c in channels) + b"\0"
    box = struct.pack("<iiii", 0, 0, width - 1, height - 1)
    attrs = [_attribute("channels", "chlist", chlist),
             _attribute("compression", "compression", bytes([_NO_COMPRESSION])),
             _attribute("dataWindow", "box2i", box),
             _attribute("displayWindow", "box2i", box),
             _attribute("lineOrder", "lineOrder", bytes([_INCREASING_Y])),
             _attribute("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
             _attribute("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
             _attribute("screenWindowWidth", "float", struct.pack("<f", 1.0))]
    for k, v in (attributes or {}).items():
        attrs.append(_attribute(k, "string", str(v).encode()))
    return struct.pack("<ii", MAGIC, 2) + b"".join(attrs) + b"\0"


class ScanlineWriter:
    """An uncompressed float EXR of (height, width, len(channels)) written in row order, strip by strip.

    write(rows): rows (n, width, C) float32, channels in the order given to the constructor. Raises OSError when
    the disk refuses (the caller reports it)."""

    def __init__(self, f, width: int, height: int, channels: list[str], attributes: dict[str, str] | None = None):
        self.f, self.width, self.height = f, width, height
        self.order = np.argsort(np.array(channels))             # the file's channel order (by name)
        self.line = 8 + 4 * width * len(channels)                # y, size, then the line's channels
        head = header(width, height, [channels[j] for j in self.order], attributes)
        start = len(head) + 8 * height
        offsets = start + self.line * np.arange(height, dtype="<u8")
        f.write(head)
        f.write(offsets.tobytes())
        self.row = 0

    def write(self, rows: np.ndarray):
        n, C = rows.shape[0], rows.shape[2]
        if rows.shape[1] != self.width or C != len(self.order) or self.row + n > self.height:
            raise ValueError(f"rows {rows.shape} do not fit a {self.width}x{self.height} image at row {self.row}")
        buf = np.empty((n, self.line), dtype=np.uint8)
        ints = buf[:, :8].view("<i4")
        ints[:, 0] = np.arange(self.row, self.row + n)
        ints[:, 1] = self.line - 8
        data = buf[:, 8:].view("<f4").reshape(n, C, self.width)
        for j, ch in enumerate(self.order):
            data[:, j] = rows[:, :, ch]
        self.f.write(buf.data)
        self.row += n

    def complete(self) -> bool:
        return self.row == self.height
