"""Raw files for the simulated camera: a linear RGB image as the Bayer mosaic a sensor records, written as a
minimal DNG (uncompressed CFA, RGGB, 12-bit, black 0, camera primaries = linear sRGB), which LibRaw (rawpy) reads
as it reads a camera's NEF or CR2."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile

WHITE_12BIT = 4095
# XYZ (D65) -> linear sRGB: with this as DNG ColorMatrix1 the "camera" space is linear sRGB, so LibRaw's sRGB
# output is the mosaic's own values.
_XYZ_TO_SRGB = (3.2406, -1.5372, -0.4986, -0.9689, 1.8758, 0.0415, 0.0557, -0.2040, 1.0570)


def mosaic(rgb: np.ndarray, white: int = WHITE_12BIT) -> np.ndarray:
    """(H, W, 3) linear RGB in [0, 1] -> (H, W) uint16 RGGB mosaic, clipped at `white` (a saturated photosite)."""
    h, w = rgb.shape[:2]
    cfa = np.empty((h, w), dtype=np.float32)
    cfa[0::2, 0::2] = rgb[0::2, 0::2, 0]
    cfa[0::2, 1::2] = rgb[0::2, 1::2, 1]
    cfa[1::2, 0::2] = rgb[1::2, 0::2, 1]
    cfa[1::2, 1::2] = rgb[1::2, 1::2, 2]
    return np.clip(np.rint(cfa * white), 0, white).astype(np.uint16)


def write_dng(path: Path, rgb: np.ndarray, white: int = WHITE_12BIT, model: str = "domesim simulated camera"):
    """Write (H, W, 3) linear RGB as a raw DNG at `path`."""
    ratios = [v for x in _XYZ_TO_SRGB for v in (int(round(x * 10000)), 10000)]
    tags = [(33421, "H", 2, (2, 2), True),                 # CFARepeatPatternDim
            (33422, "B", 4, (0, 1, 1, 2), True),           # CFAPattern: R G / G B
            (50706, "B", 4, (1, 4, 0, 0), True),           # DNGVersion 1.4
            (50708, "s", 0, model, True),                  # UniqueCameraModel
            (50714, "H", 1, (0,), True),                   # BlackLevel
            (50717, "H", 1, (white,), True),               # WhiteLevel
            (50721, "2i", 9, ratios, True),                # ColorMatrix1 (XYZ -> camera)
            (50728, "2I", 3, [1, 1, 1, 1, 1, 1], True),    # AsShotNeutral: white balance 1
            (50778, "H", 1, (21,), True)]                  # CalibrationIlluminant1: D65
    tifffile.imwrite(str(path), mosaic(rgb, white), photometric=32803, extratags=tags, subfiletype=0)
