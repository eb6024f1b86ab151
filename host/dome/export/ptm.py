"""RTIViewer's polynomial texture map: an LRGB PTM fit (rtifit.py) as a `.ptm` file (PTM_1.2, PTM_FORMAT_LRGB,
uncompressed), laid out as the PTM format description and relight's LRti reader (src/legacy_rti.cpp) read it.

The file: six text lines (version, format, width, height, six scales, six integer biases), then width * height * 6
bytes (each pixel's a0..a5 as c = a / scale + bias, rounded), then width * height * 3 bytes (the colour, c * 255);
both blocks row by row from the image's bottom row up, pixels left to right (PTM's origin is the bottom left). The
coefficients are in 0-255 units of luminance, as RTIBuilder writes them (scales near 1) and as relight's reader
takes them (it divides both the byte and the bias by 255)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomic import replacing
from .rtifit import RtiFit


def ptm_quantisation(fit: RtiFit) -> tuple[np.ndarray, np.ndarray]:
    """(scale, bias) (6,) of the coefficients in 0-255 luminance units: code = a / scale + bias."""
    lo, hi = fit.lo[3:] * 255.0, fit.hi[3:] * 255.0
    scale = np.maximum(hi - lo, 1e-6) / 255.0
    return scale, np.round(-lo / scale)


def write_ptm(fit: RtiFit, path: Path) -> Path:
    """The LRGB fit as an uncompressed `.ptm` (PTM_1.2), written atomically, strip by strip."""
    if fit.basis.name != "ptm":
        raise ValueError(f"a .ptm file holds a PTM, not a {fit.basis.name} fit")
    scale, bias = ptm_quantisation(fit)
    head = (f"PTM_1.2\nPTM_FORMAT_LRGB\n{fit.width}\n{fit.height}\n" + " ".join(f"{s:.9g}" for s in scale) + "\n"
            + " ".join(str(int(b)) for b in bias) + "\n").encode()
    s32, b32 = scale.astype(np.float32), bias.astype(np.float32)
    path = Path(path)
    with replacing(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(head)
            for _, _, a in fit.strips(bottom_up=True):
                codes = np.round(a[::-1, :, 3:] * np.float32(255) / s32 + b32)
                f.write(np.clip(codes, 0, 255).astype(np.uint8).tobytes())
            for _, _, a in fit.strips(bottom_up=True):
                f.write(np.clip(np.round(a[::-1, :, :3] * 255), 0, 255).astype(np.uint8).tobytes())
    return path
