"""Polynomial texture maps for RTIViewer and relight: the project's own LRGB PTM fit of a stack, and the `.ptm`
file (PTM_1.2, PTM_FORMAT_LRGB, uncompressed) as the PTM format description and relight's LRti reader
(src/legacy_rti.cpp) lay it out.

The fit (Malzbender et al. 2001) works on display values (sRGB-encoded, 0-1), as PTM viewers show them. Each pixel's
colour is taken as fixed and its brightness as lit: I_k(rgb) = L_k * c(rgb), where c is the pixel's colour (the
mean image's, its largest channel 1) and L_k the least-squares scalar that best matches sample k to c. L is fitted
by the biquadratic in the light's projected direction (u, v) = (lx, ly):
    L(u, v) = a0 u^2 + a1 v^2 + a2 u v + a3 u + a4 v + a5,
with one least-squares solve per pixel through the pseudo-inverse of the (K, 6) basis (the same for every pixel).

The file: six text lines (version, format, width, height, six scales, six integer biases), then width * height * 6
bytes (each pixel's a0..a5 as c = a / scale + bias, rounded), then width * height * 3 bytes (the colour, c * 255);
both blocks row by row from the image's bottom row up, pixels left to right (PTM's origin is the bottom left). The
coefficients are in 0-255 units of luminance, as RTIBuilder writes them (scales near 1) and as relight's reader
takes them (it divides both the byte and the bias by 255)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import stack as st
from ..atomic import replacing
from ..fit.strips import StripReader
from .lpfolder import export_directions

STRIP_PIXELS = 1 << 18


def ptm_terms(directions: np.ndarray) -> np.ndarray:
    """(K, 6) u^2, v^2, uv, u, v, 1 of unit light directions (K, 3) (x image right, y image top)."""
    u, v = directions[:, 0], directions[:, 1]
    return np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=1)


@dataclass
class PTM:
    """An LRGB PTM: luminance coefficients (H, W, 6) float32 and colour (H, W, 3) float32 in [0, 1] (display)."""
    coefficients: np.ndarray
    colour: np.ndarray

    def render(self, direction) -> np.ndarray:
        """(H, W, 3) display values in [0, 1] under a light direction (3,)."""
        terms = ptm_terms(np.asarray(direction, dtype=np.float64).reshape(1, 3))[0].astype(np.float32)
        lum = self.coefficients @ terms
        return np.clip(lum[..., None] * self.colour, 0, 1)


def fit_ptm(stack: st.Stack, directions: np.ndarray | None = None, progress=None) -> PTM:
    """The stack's LRGB PTM, read strip by strip (the strips' memory: about 1.6 KB a pixel-row of 64 images, as
    the fit's reader holds them). directions (K, 3): the lights in image order (default: the exports' directions,
    from the image centre: lpfolder.export_directions)."""
    dirs = np.asarray(directions if directions is not None else export_directions(stack), dtype=np.float64)
    pinv = np.linalg.pinv(ptm_terms(dirs)).astype(np.float32)            # (6, K)
    reader = StripReader(stack, native=True)
    try:
        H, W, K = reader.height, reader.width, len(stack.images)
        # 16-bit linear images (a session's): each image's display values through a table of its 65536 codes
        luts = [st.display_table(s) for s in reader.pixel_scale] if reader.native else None
        coeffs = np.empty((H, W, 6), dtype=np.float32)
        colour = np.empty((H, W, 3), dtype=np.float32)
        rows = max(1, STRIP_PIXELS // W)
        for y0 in range(0, H, rows):
            y1 = min(H, y0 + rows)
            pix = reader.read(y0, y1)

            def display(k):
                return luts[k][pix[k]] if luts is not None else st.linear_to_srgb(np.clip(pix[k], 0, 1))
            mean = np.zeros((y1 - y0, W, 3), dtype=np.float32)
            for k in range(K):
                mean += display(k)
            c = mean / np.maximum(mean.max(axis=-1, keepdims=True), np.float32(1e-6))
            cc = np.maximum((c * c).sum(axis=-1), np.float32(1e-6))
            acc = np.zeros((y1 - y0, W, 6), dtype=np.float32)
            for k in range(K):
                lum = (display(k) * c).sum(axis=-1) / cc                    # (r, W): sample k's brightness
                acc += lum[..., None] * pinv[:, k]
            coeffs[y0:y1], colour[y0:y1] = acc, c
            if progress:
                progress(y1, H)
    finally:
        reader.close()
    return PTM(coeffs, colour)


def write_ptm(ptm: PTM, path: Path) -> Path:
    """The PTM as an uncompressed LRGB `.ptm` (PTM_1.2), written atomically."""
    a = ptm.coefficients * np.float32(255.0)          # (luminance in 0-255 units)
    H, W = a.shape[:2]
    lo = a.reshape(-1, 6).min(axis=0).astype(np.float64)
    hi = a.reshape(-1, 6).max(axis=0).astype(np.float64)
    scale = np.maximum(hi - lo, 1e-6) / 255.0
    bias = np.round(-lo / scale)
    head = (f"PTM_1.2\nPTM_FORMAT_LRGB\n{W}\n{H}\n" + " ".join(f"{s:.9g}" for s in scale) + "\n"
            + " ".join(str(int(b)) for b in bias) + "\n").encode()
    codes = np.clip(np.round(a[::-1] / scale.astype(np.float32) + bias.astype(np.float32)), 0, 255).astype(np.uint8)
    rgb = np.clip(np.round(ptm.colour[::-1] * 255), 0, 255).astype(np.uint8)
    path = Path(path)
    with replacing(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(head)
            f.write(codes.tobytes())
            f.write(rgb.tobytes())
    return path
