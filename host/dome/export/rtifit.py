"""The project's own RTI fits of a stack, for the RTI viewers' formats: the LRGB PTM (Malzbender et al. 2001) and
the RGB HSH of order 2 (hemispherical harmonics, Gautron et al. 2004, in the basis and term order relight and
RTIViewer use). Both are least-squares fits on display values (sRGB-encoded, 0-1), as the viewers show them.

A fit is streamed: the stack is read strip by strip, each strip fitted and appended to a spool file (float16,
row by row), so that the writers (ptm.py, rtifile.py, relightweb.py) read it back strip by strip and no format
holds a whole image of coefficients: at 100 MP an HSH is 2.7 G coefficients.

Per pixel the spool holds, for "lrgb": the colour (r, g, b; the mean image's, its largest channel 1) then the six
luminance terms in PTM's file order (a0..a5: u^2, v^2, uv, u, v, 1, with u, v the light's lx, ly); for "rgb": the
nine HSH terms of each channel, term-major (t0r t0g t0b t1r ...), the order of relight's planes."""
from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import stack as st
from ..atomic import temp_path
from ..fit.strips import StripReader

STRIP_PIXELS = 1 << 17           # (a strip's samples: 64 images x 3 x 4 bytes a pixel, 96 MiB)
SPOOL_DTYPE = np.float16


def ptm_weights(directions: np.ndarray) -> np.ndarray:
    """(K, 6) u^2, v^2, uv, u, v, 1 of unit light directions (K, 3) (x image right, y image top)."""
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    u, v = d[:, 0], d[:, 1]
    return np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=1)


def hsh_weights(directions: np.ndarray) -> np.ndarray:
    """(K, 9) the order-2 hemispherical harmonics of unit light directions (K, 3), in relight's and RTIViewer's
    order; the elevation is held 0.57 degrees above the horizon, as relight holds it."""
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    phi = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * math.pi)
    theta = np.minimum(np.arccos(np.clip(d[:, 2], -1, 1)), math.pi / 2 - 0.01)
    c = np.cos(theta)
    s = np.sqrt(np.maximum(c - c * c, 0.0))
    cp, sp = np.cos(phi), np.sin(phi)
    return np.stack([np.full_like(c, 1 / math.sqrt(2 * math.pi)),
                     math.sqrt(6 / math.pi) * cp * s,
                     math.sqrt(3 / (2 * math.pi)) * (2 * c - 1),
                     math.sqrt(6 / math.pi) * sp * s,
                     math.sqrt(30 / math.pi) * np.cos(2 * phi) * (c * c - c),
                     math.sqrt(30 / math.pi) * cp * (2 * c - 1) * s,
                     math.sqrt(5 / (2 * math.pi)) * (1 - 6 * c + 6 * c * c),
                     math.sqrt(30 / math.pi) * (2 * c - 1) * s * sp,
                     math.sqrt(30 / math.pi) * (c * c - c) * np.sin(2 * phi)], axis=1)


@dataclass(frozen=True)
class Basis:
    name: str                                          # "ptm" or "hsh" (relight's `type`)
    colorspace: str                                    # "lrgb" (one colour, a lit luminance) or "rgb"
    terms: int                                         # functions of the light
    weights: Callable[[np.ndarray], np.ndarray]        # (K, 3) directions -> (K, terms)

    @property
    def channels(self) -> int:
        """Values per pixel in the spool."""
        return 3 + self.terms if self.colorspace == "lrgb" else 3 * self.terms


BASES = {"ptm": Basis("ptm", "lrgb", 6, ptm_weights), "hsh": Basis("hsh", "rgb", 9, hsh_weights)}


@dataclass
class RtiFit:
    """A fitted RTI spooled on disk: (height, width, basis.channels) values, with each value's range over the
    image (`lo`, `hi`, (channels,)), which the formats' 8-bit quantisation needs before their first byte."""
    basis: Basis
    width: int
    height: int
    spool: Path
    lo: np.ndarray
    hi: np.ndarray
    directions: np.ndarray          # (K, 3) the lights it was fitted from, in image order

    def read(self, y0: int, y1: int) -> np.ndarray:
        """Rows [y0, y1) as (y1 - y0, width, channels) float32."""
        row = self.width * self.basis.channels
        a = np.fromfile(self.spool, dtype=SPOOL_DTYPE, count=(y1 - y0) * row,
                        offset=y0 * row * np.dtype(SPOOL_DTYPE).itemsize)
        return a.reshape(y1 - y0, self.width, self.basis.channels).astype(np.float32)

    def strips(self, rows: int | None = None, bottom_up: bool = False) -> Iterator[tuple[int, int, np.ndarray]]:
        """(y0, y1, rows) strips of about STRIP_PIXELS pixels, top down (or bottom up: PTM and RTI files)."""
        rows = rows or max(1, STRIP_PIXELS // self.width)
        starts = list(range(0, self.height, rows))
        for y0 in (reversed(starts) if bottom_up else starts):
            y1 = min(self.height, y0 + rows)
            yield y0, y1, self.read(y0, y1)

    def render(self, direction, y0: int = 0, y1: int | None = None) -> np.ndarray:
        """(rows, W, 3) display values in [0, 1] under a light direction (3,), rows [y0, y1) (default all)."""
        a = self.read(y0, self.height if y1 is None else y1)
        w = self.basis.weights(np.asarray(direction, dtype=np.float64))[0].astype(np.float32)
        if self.basis.colorspace == "lrgb":
            return np.clip((a[..., 3:] @ w)[..., None] * a[..., :3], 0, 1)
        t = self.basis.terms
        return np.clip(np.einsum("hwjc,j->hwc", a.reshape(*a.shape[:2], t, 3), w), 0, 1)

    def remove(self):
        self.spool.unlink(missing_ok=True)


def fit_rti(stack: st.Stack, basis: Basis | str, scratch: Path, directions: np.ndarray | None = None,
            progress=None) -> RtiFit:
    """Fit `basis` to every pixel of the stack, strip by strip, into a spool file in the folder `scratch` (on the
    export's own disk: at 100 MP an HSH spool is 5.4 GB). directions (K, 3): the lights in image order (default:
    the exports' directions, from the image centre: lpfolder.export_directions)."""
    basis = BASES[basis] if isinstance(basis, str) else basis
    return fit_rtis(stack, [basis], scratch, directions, progress)[basis.name]


def fit_rtis(stack: st.Stack, bases: list, scratch: Path, directions: np.ndarray | None = None,
             progress=None) -> dict[str, RtiFit]:
    """fit_rti for several bases in one reading of the stack: {name: RtiFit}."""
    from .lpfolder import export_directions

    bases = [BASES[b] if isinstance(b, str) else b for b in bases]
    dirs = np.asarray(directions if directions is not None else export_directions(stack), dtype=np.float64)
    pinvs = [np.linalg.pinv(b.weights(dirs)).astype(np.float32) for b in bases]      # (terms, K) each
    scratch = Path(scratch)
    scratch.mkdir(parents=True, exist_ok=True)
    spools = [temp_path(scratch / f"{b.name}.spool") for b in bases]   # (a killed export's: the owner's sweep)
    lo = [np.full(b.channels, np.inf, dtype=np.float64) for b in bases]
    hi = [np.full(b.channels, -np.inf, dtype=np.float64) for b in bases]
    reader = StripReader(stack, native=True)
    outs, pool = [], None
    try:
        H, W, K = reader.height, reader.width, len(stack.images)
        # 16-bit linear images (a session's): each image's display values through a table of its 65536 codes
        luts = [st.display_table(s) for s in reader.pixel_scale] if reader.native else None
        rows = max(1, STRIP_PIXELS // W)
        outs = [open(p, "wb") for p in spools]
        pool = ThreadPoolExecutor(2)
        for y0 in range(0, H, rows):
            y1 = min(H, y0 + rows)
            pix = reader.read(y0, y1)
            samples = np.empty((K, y1 - y0, W, 3), dtype=np.float32)
            if luts is not None:            # (numpy's take runs without the GIL: two images at a time)
                list(pool.map(lambda k: np.take(luts[k], pix[k], out=samples[k]), range(K)))
            else:
                for k in range(K):
                    samples[k] = st.linear_to_srgb(np.clip(pix[k], 0, 1))
            samples = samples.reshape(K, -1, 3)
            for i, b in enumerate(bases):
                values = _fit_strip(b, samples, pinvs[i])
                lo[i] = np.minimum(lo[i], values.min(axis=0))
                hi[i] = np.maximum(hi[i], values.max(axis=0))
                outs[i].write(values.astype(SPOOL_DTYPE).tobytes())
            if progress:
                progress(y1, H)
        for f in outs:
            f.close()
        pool.shutdown()
    except BaseException:
        for f, p in zip(outs, spools):
            f.close()
            p.unlink(missing_ok=True)
        raise
    finally:
        reader.close()
        if pool is not None:
            pool.shutdown()
    return {b.name: RtiFit(b, W, H, p, lo[i], hi[i], dirs) for i, (b, p) in enumerate(zip(bases, spools))}


def _fit_strip(basis: Basis, samples: np.ndarray, pinv: np.ndarray) -> np.ndarray:
    """One strip's values (pixels, channels) from its images' display values samples (K, pixels, 3): one matrix
    product of the (terms, K) pseudo-inverse with the samples."""
    K, P = samples.shape[:2]
    if basis.colorspace == "lrgb":
        # The pixel's colour c is fixed and its brightness lit: sample k = L_k * c, L_k = (s_k . c) / (c . c) the
        # least-squares scalar; and pinv @ L = sum over channels of c_ch (pinv @ s_ch) / (c . c): one product.
        mean = samples.sum(axis=0)
        c = mean / np.maximum(mean.max(axis=-1, keepdims=True), np.float32(1e-6))
        cc = np.maximum((c * c).sum(axis=-1), np.float32(1e-6))
        a = (pinv @ samples.reshape(K, P * 3)).reshape(basis.terms, P, 3)
        lum = (a[..., 0] * c[:, 0] + a[..., 1] * c[:, 1] + a[..., 2] * c[:, 2]) / cc      # (terms, P)
        return np.concatenate([c, lum.T], axis=-1)
    coeffs = pinv @ samples.reshape(K, P * 3)                               # (terms, P * 3)
    return coeffs.reshape(basis.terms, P, 3).transpose(1, 0, 2).reshape(P, basis.channels)
