"""RTIViewer's `.rti` file of an HSH fit (rtifit.py): the "universal" RTI layout, as RTIViewer writes it and
relight's LRti::loadHSH (src/legacy_rti.cpp) reads it.

The file: a comment line `#HSH1.2`; then text lines: the RTI type (3, HSH); width, height and components (3); the
basis terms, the basis type (2) and the element size (1); then binary: the terms' scales and biases as
little-endian float32 (terms each); then one byte per coefficient, rows from the image's top row down (unlike a
.ptm: relight's loadHSH turns them into its bottom-up PTM order, its encodeUniversal writes them top first), pixels
left to right, for each pixel the red terms, then the green, then the blue. A coefficient is
byte / 255 * scale + bias, in display units (0-1)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomic import replacing
from .rtifit import RtiFit


def rti_quantisation(fit: RtiFit) -> tuple[np.ndarray, np.ndarray]:
    """(scale, bias) (terms,) float32 shared by the three channels: coefficient = byte / 255 * scale + bias."""
    t = fit.basis.terms
    lo = fit.lo.reshape(t, 3).min(axis=1)
    hi = fit.hi.reshape(t, 3).max(axis=1)
    return np.maximum(hi - lo, 1e-6).astype(np.float32), lo.astype(np.float32)


def write_hsh_rti(fit: RtiFit, path: Path) -> Path:
    """The HSH fit as an `.rti` file, written atomically, strip by strip."""
    if fit.basis.name != "hsh":
        raise ValueError(f"an .rti file here holds an HSH, not a {fit.basis.name} fit")
    t = fit.basis.terms
    scale, bias = rti_quantisation(fit)
    head = f"#HSH1.2\n3\n{fit.width} {fit.height} 3\n{t} 2 1\n".encode()
    path = Path(path)
    with replacing(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(head)
            f.write(scale.astype("<f4").tobytes())
            f.write(bias.astype("<f4").tobytes())
            for _, _, a in fit.strips():
                # (pixel, channel, term): for each pixel its red terms, then green, then blue; one pass into a
                # contiguous array (tobytes of a transposed view copies it element by element)
                v = np.subtract(a.reshape(a.shape[0], fit.width, t, 3).transpose(0, 1, 3, 2), bias)
                v *= np.float32(255) / scale
                np.rint(v, out=v)
                np.clip(v, 0, 255, out=v)
                f.write(v.astype(np.uint8).tobytes())
    return path
