"""The lamp's specular highlight on each sphere: the brightest compact blob inside the sphere's disc (above half
its peak), located by the background-subtracted, intensity-weighted centroid of the blob and a small halo (a
clipped highlight is a plateau: its centroid is still its centre), and turned into the reflected ray that points
at the lamp."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .camera import pixel_rays
from .spheres import Sphere


def highlight(img: np.ndarray, sphere: Sphere, min_contrast: float = 5.0, halo: int = 2) -> tuple[float, float] | None:
    """(col, row) of the highlight on `sphere` in the (H, W) monochrome image, or None when there is none (a dead
    lamp, or the reflection falls outside the ball's visible part)."""
    cx, cy = sphere.centre_px
    r = sphere.radius_px * 0.97          # stay off the limb (bloom from the baseplate)
    r0, r1 = int(max(cy - r, 0)), int(min(cy + r + 1, img.shape[0]))
    c0, c1 = int(max(cx - r, 0)), int(min(cx + r + 1, img.shape[1]))
    sub = img[r0:r1, c0:c1].astype(np.float64)
    rr, cc = np.mgrid[r0:r1, c0:c1]
    disc = np.hypot(cc - cx, rr - cy) <= r
    vals = np.where(disc, sub, -np.inf)
    peak = vals.max()
    base = np.median(sub[disc])
    if not np.isfinite(peak) or peak < min_contrast * max(base, 1e-4) or peak < 0.05:
        return None
    thr = base + 0.5 * (peak - base)
    lab, _ = ndimage.label(vals >= thr)
    i, j = np.unravel_index(np.argmax(vals), vals.shape)
    blob = lab == lab[i, j]
    if blob.sum() > 0.02 * disc.sum():   # not compact: a reflection of something broad, not a lamp
        return None
    # Centroid over the blob grown by `halo` pixels, background subtracted: the highlight's tails carry its
    # sub-pixel position (a half-peak cut would round a two-pixel glint to the pixel grid).
    grown = ndimage.binary_dilation(blob, iterations=halo) & disc
    w = np.where(grown, np.clip(sub - base, 0, None), 0.0)
    return float((w * cc).sum() / w.sum()), float((w * rr).sum() / w.sum())


def reflected_ray(camera: dict, sphere: Sphere, col: float, row: float):
    """The point on the sphere seen at pixel (col, row) and the unit direction of the ray reflected there
    (toward the lamp); None if the pixel's ray misses the sphere."""
    o = np.asarray(camera["position_mm"], dtype=float)
    d = pixel_rays(camera, np.array([col]), np.array([row]))[0]
    oc = o - sphere.centre_mm
    b = d @ oc
    disc = b * b - (oc @ oc - sphere.radius_mm ** 2)
    if disc <= 0:
        return None
    p = o + (-b - np.sqrt(disc)) * d
    n = (p - sphere.centre_mm) / sphere.radius_mm
    return p, d - 2 * (d @ n) * n
