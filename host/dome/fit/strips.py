"""Streaming I/O for the fit: every image of a stack read strip by strip (all open at once, rows in order, so a
JPEG is decoded once), and output maps written strip by strip to temporary files renamed only when complete."""
from __future__ import annotations

import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from ..atomic import commit, temp_path
from ..stack import LINEAR_SUFFIXES, Stack, StackError, srgb_to_linear, subtract_ambient
from .exr import ScanlineWriter


class FitError(ValueError):
    """Input the fit cannot use; the message says which file or parameter and what to do."""


class StripReader:
    """Rows [y0, y1) of every image of `stack` (image order), as float32 linear RGB in a (K, rows, W, 3) array:
    one contiguous plane per image, so each decoded strip is copied in whole (no per-pixel interleaving), and the
    images are decoded on `threads` threads (OpenImageIO releases the GIL while it decodes). A returned strip stays
    valid until the read after the next one (two buffers in turn).

    native=True: when every image is linear 16-bit (a session's processing copies, 16-bit TIFF/PNG), strips are
    the images' own uint16 values, and `pixel_scale` (K,) is what turns them into linear values (1/65535 and the
    exposure): the kernel scales them as it reads (converting to float32 here was two thirds of the reading's CPU
    time, and half the bytes go through memory). Otherwise strips are float32 and `pixel_scale` is 1.

    Requests must move forward; a request may start up to `keep` rows before the end of the previous one (the
    halo of a 3x3 neighbourhood), those rows are served from memory.

    An image with ambient weights has the room's light (its weights of the stack's ambient frames, read strip by
    strip beside the images) subtracted, except in channel values at full scale (stack.subtract_ambient); such a
    stack is read as float32."""

    def __init__(self, stack: Stack, keep: int = 2, threads: int | None = None, native: bool = False):
        self.stack = stack
        self.inputs, self.encodings, self.scale, self.formats = [], [], [], []
        shape = None
        try:
            for im in stack.images:
                path = stack.root / im.file
                inp = oiio.ImageInput.open(str(path))
                if inp is None:
                    raise FitError(f"cannot read {path}: {oiio.geterror() or 'not an image OpenImageIO knows'}")
                self.inputs.append(inp)
                spec = inp.spec()
                if shape is None:
                    shape, first = (spec.height, spec.width), path
                elif (spec.height, spec.width) != shape:
                    raise FitError(f"{path} is {spec.width}x{spec.height} but {first.name} is {shape[1]}x{shape[0]}: "
                                   "every image of a stack must have the same size (was the camera's image size "
                                   "changed mid-session?)")
                if stack.source == "lp":
                    enc = "linear" if path.suffix.lower() in LINEAR_SUFFIXES else "srgb"
                else:
                    enc = stack.encoding
                self.encodings.append(enc)
                # 8-bit sRGB is decoded as bytes and linearised through a table (cheaper than the power law).
                self.formats.append("uint8" if enc == "srgb" and spec.format.size == 1 else "float")
                self.scale.append(1.0 / im.exposure)
        except BaseException:
            self.close()
            raise
        self.height, self.width = shape
        self.nchannels = [inp.spec().nchannels for inp in self.inputs]
        self.weights = [im.ambient_weights if stack.ambient else None for im in stack.images]
        self.ambient_inputs = []
        for a in stack.ambient if any(self.weights) else ():
            inp = oiio.ImageInput.open(str(stack.root / a.file))
            if inp is None:
                self.close()
                raise FitError(f"cannot read the ambient frame {stack.root / a.file}: {oiio.geterror()}")
            if (inp.spec().height, inp.spec().width) != shape:
                inp.close()
                self.close()
                raise FitError(f"the ambient frame {a.file} is not the size of the images")
            self.ambient_inputs.append(inp)
        self._ambient_rows: np.ndarray | None = None     # (J, rows, W, 3) of the strip being read
        self.native = native and not self.ambient_inputs and all(
            enc == "linear" and inp.spec().format == oiio.UINT16 for enc, inp in zip(self.encodings, self.inputs))
        if self.native:
            self.formats = ["uint16"] * len(self.inputs)
            self.pixel_scale = np.array(self.scale) / 65535.0
        else:
            self.pixel_scale = np.ones(len(self.inputs))
        self.dtype = np.uint16 if self.native else np.float32
        self.keep = keep
        self._pool = ThreadPoolExecutor(max(1, threads or os.cpu_count() or 1))
        # Two strip buffers used in turn (the caller fits one while the next is read): fresh ones for every
        # strip cost a page fault per 4 KiB, a tenth of the fit's time at 10 MP.
        self._buffers: list[np.ndarray | None] = [None, None]
        self._turn = 0
        self._tail = None          # (K, rows, W, 3) last rows read
        self._tail_start = 0
        self._next = 0             # next row each input will decode

    def read(self, y0: int, y1: int) -> np.ndarray:
        if not 0 <= y0 < y1 <= self.height:
            raise ValueError(f"rows {y0}-{y1} outside the image (height {self.height})")
        K = len(self.inputs)
        out = self._buffer((K, y1 - y0, self.width, 3))
        start = y0
        if y0 < self._next:
            if self._tail is None or y0 < self._tail_start:
                raise ValueError("strip reads must move forward")
            n = min(self._next, y1) - y0
            out[:, :n] = self._tail[:, y0 - self._tail_start:y0 - self._tail_start + n]
            start = y0 + n
        if start < y1:
            if self.ambient_inputs:
                self._ambient_rows = np.stack([np.asarray(a.read_scanlines(0, 0, start, y1, 0, 0, 3, "float"))
                                               .reshape(y1 - start, self.width, -1)[..., :3]
                                               for a in self.ambient_inputs])
            for _ in self._pool.map(lambda k: self._decode(k, start, y1, out[k, start - y0:]), range(K)):
                pass
            self._next = y1
        t0 = max(y0, y1 - self.keep)
        self._tail = out[:, t0 - y0:].copy()
        self._tail_start = t0
        return out

    def _buffer(self, shape) -> np.ndarray:
        """A C-contiguous array of `shape` (self.dtype) in the buffer whose turn it is (valid until the read after
        next)."""
        n = int(np.prod(shape))
        buf = self._buffers[self._turn]
        if buf is None or buf.size < n:
            buf = self._buffers[self._turn] = np.empty(n, dtype=self.dtype)
        self._turn ^= 1
        return buf[:n].reshape(shape)

    def _decode(self, k: int, start: int, stop: int, dest: np.ndarray):
        """Rows [start, stop) of image k, linear and exposure-scaled (native: as stored), into dest (rows, W, 3)."""
        inp = self.inputs[k]
        nch = self.nchannels[k]
        arr = inp.read_scanlines(0, 0, start, stop, 0, 0, min(nch, 3), self.formats[k])
        if arr is None:
            raise FitError(f"cannot decode rows {start}-{stop} of {self.stack.images[k].file}: "
                           f"{inp.geterror() or oiio.geterror()}")
        arr = np.asarray(arr).reshape(stop - start, self.width, -1)
        if self.native:
            dest[...] = arr        # (scaled by the kernel: pixel_scale)
            return
        if self.formats[k] == "uint8":
            arr = _SRGB8[arr]
        elif self.encodings[k] == "srgb":
            arr = srgb_to_linear(arr)
        dest[...] = arr            # (a grey image's one channel is broadcast to R, G, B)
        if self.weights[k] and self._ambient_rows is not None:
            room = sum(np.float32(w) * self._ambient_rows[j] for j, w in enumerate(self.weights[k]) if w)
            np.copyto(dest, subtract_ambient(dest, room))
        if self.scale[k] != 1.0:
            dest *= np.float32(self.scale[k])

    def close(self):
        for inp in self.inputs + getattr(self, "ambient_inputs", []):
            inp.close()
        self.inputs, self.ambient_inputs = [], []
        if getattr(self, "_pool", None) is not None:
            self._pool.shutdown()
            self._pool = None


# sRGB decoding of every 8-bit code value (IEC 61966-2-1).
_SRGB8 = srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)


class MapWriter:
    """One output image written strip by strip into a temporary file; `commit()` renames it into place."""

    def __init__(self, path: Path, width: int, height: int, channels: list[str], dtype: str = "float",
                 attributes: dict | None = None, compression: str = "zip"):
        self.path = Path(path)
        self.tmp = temp_path(self.path)
        self.dtype = dtype
        self.row = 0
        self.failure: str | None = None
        self.exr_file = None
        if self.path.suffix == ".exr" and dtype == "float" and compression == "none":
            # (the default maps: written by exr.py, a quarter of OpenEXR's CPU time; see there)
            try:
                self.exr_file = open(self.tmp, "wb")
                self.exr = ScanlineWriter(self.exr_file, width, height, channels, attributes)
            except OSError as exc:
                self._close_exr_file()
                raise FitError(f"cannot write {self.path}: {exc}") from exc
            self.out = None
            return
        fmt = {"float": oiio.FLOAT, "half": oiio.HALF, "uint16": oiio.UINT16, "uint8": oiio.UINT8}[dtype]
        spec = oiio.ImageSpec(width, height, len(channels), fmt)
        spec.channelnames = tuple(channels)
        for k, v in (attributes or {}).items():
            spec.attribute(k, v)
        if self.path.suffix in (".exr", ".tif"):
            spec.attribute("compression", compression)
        self.out = oiio.ImageOutput.create(str(self.tmp))
        if self.out is None or not self.out.open(str(self.tmp), spec):
            raise FitError(f"cannot write {self.path}: {oiio.geterror()}")

    def write(self, rows: np.ndarray):
        # After one failed write the file is lost, and OpenEXR blocks for ever in the next: none is attempted.
        if self.failure:
            raise FitError(self.failure)
        if self.dtype == "uint8" and rows.dtype == np.uint8:
            rows = np.ascontiguousarray(rows)          # bytes as they are (packed bits: visibility.tif)
        else:
            rows = np.ascontiguousarray(rows, dtype=np.float32)
            if self.dtype in ("uint16", "uint8"):
                rows = np.clip(rows, 0, 1)
        if self.exr_file is not None:
            try:
                self.exr.write(rows)
            except OSError as exc:
                self._fail(str(exc))
        elif not self.out.write_scanlines(self.row, self.row + rows.shape[0], 0, rows):
            self._fail(self.out.geterror())
        self.row += rows.shape[0]

    def _fail(self, error: str):
        self.failure = (f"cannot write {self.path}: {error or 'the write failed'} "
                        f"({_free_space(self.path.parent)}: disk full? free space there, then fit again)")
        raise FitError(self.failure)

    def commit(self):
        if self.failure:
            raise FitError(self.failure)
        if self.exr_file is not None:
            if not self.exr.complete():
                self._fail(f"{self.exr.row} of {self.exr.height} rows written")
            try:
                self.exr_file.flush()
            except OSError as exc:
                self._fail(str(exc))
            self._close_exr_file()
        else:
            if not self.out.close():
                self._fail(oiio.geterror())
            self.out = None
        try:
            commit(self.tmp, self.path)
        except OSError as exc:
            self._fail(str(exc))

    def _close_exr_file(self):
        f, self.exr_file = self.exr_file, None
        if f is not None:
            try:
                f.close()
            except OSError:
                pass            # (a discarded file's last buffered bytes: it is removed anyway)

    def discard(self):
        self._close_exr_file()
        if self.out is not None:
            self.out.close()
            self.out = None
        self.tmp.unlink(missing_ok=True)


def _free_space(folder: Path) -> str:
    try:
        return f"{shutil.disk_usage(folder).free / 1e6:.0f} MB free on its disk"
    except OSError:
        return "free space unknown"


def read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A mask image (nonzero = fit this pixel) as a (H, W) uint8 array of the stack's size."""
    from ..stack import read_image
    try:
        m = read_image(Path(path), encoding="linear")
    except StackError as exc:
        raise FitError(str(exc)) from None
    if m.shape[:2] != tuple(shape):
        raise FitError(f"mask {path} is {m.shape[1]}x{m.shape[0]}, the stack is {shape[1]}x{shape[0]}")
    mask = (m.max(axis=2) > 0).astype(np.uint8)
    if not mask.any():
        raise FitError(f"mask {path} excludes every pixel: nothing to fit (white = fit, black = leave out)")
    return mask
