"""Is a frame lit from its lamp's side? Two scores: the brightness centroid (before enough frames are verified) and
the shading against a Lambertian prediction from the verified frames (lamp against its mirror image)."""
from __future__ import annotations

import numpy as np

from .registration import channel_mean


def lit_side_score(img: np.ndarray, light: np.ndarray) -> float:
    """How far the image's brightness centroid lies toward the lamp's side, in [-1, 1]-ish units.

    Near light makes the half of the field nearer a lamp brighter, and shading does the same on a relief; a frame
    lit by the opposite lamp scores negative."""
    mono = np.asarray(img, dtype=np.float64)
    if mono.ndim == 3:
        mono = channel_mean(mono)
    h, w = mono.shape
    ys, xs = np.mgrid[0:h, 0:w]
    total = mono.sum()
    if total <= 0:
        return 0.0
    cx = ((mono * xs).sum() / total - (w - 1) / 2) / (w / 2)
    cy = -((mono * ys).sum() / total - (h - 1) / 2) / (h / 2)  # toward image top
    d = np.asarray(light[:2], dtype=np.float64)
    n = np.linalg.norm(d)
    return float((cx * d[0] + cy * d[1]) / n) if n > 0 else 0.0


def shading_side_score(ref_dirs: np.ndarray, ref_blocks: np.ndarray, blocks: np.ndarray,
                       light: np.ndarray) -> float | None:
    """How much better the frame's block means (B,) match the Lambertian prediction for its lamp `light` (3,) than
    for that lamp mirrored through the dome's axis (-x, -y, z): the difference of the two correlations, in [-2, 2].

    The prediction fits, per block, albedo x normal to the verified frames (ref_dirs (N, 3) unit, ref_blocks (N, B))
    by least squares. None when those directions do not span 3-D well enough or a prediction is flat."""
    L = np.asarray(ref_dirs, dtype=np.float64)
    if len(L) < 3 or np.linalg.svd(L, compute_uv=False)[-1] < 0.1 * np.sqrt(len(L)):
        return None
    X = np.linalg.lstsq(L, np.asarray(ref_blocks, dtype=np.float64), rcond=None)[0]      # (3, B)
    light = np.asarray(light, dtype=np.float64) / np.linalg.norm(light)
    own = np.maximum(light @ X, 0.0)
    mirrored = np.maximum((light * np.array([-1.0, -1.0, 1.0])) @ X, 0.0)
    b = np.asarray(blocks, dtype=np.float64)
    if min(own.std(), mirrored.std(), b.std()) <= 0.0:
        return None
    return float(np.corrcoef(b, own)[0, 1] - np.corrcoef(b, mirrored)[0, 1])


SIDE_BLOCKS = 32       # the side check's grid of block means
