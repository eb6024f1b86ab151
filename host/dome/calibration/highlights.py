"""The lamp's specular highlight on each sphere: the compact blob inside the sphere's disc (above half its peak)
that carries the most light, located by the background-subtracted, intensity-weighted centroid of the blob and a
small halo (a clipped highlight is a plateau: its centroid is still its centre), and turned into the reflected ray
that points at the lamp."""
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
    lab, n = ndimage.label(vals >= thr)
    idx = np.arange(1, n + 1)
    size = ndimage.sum(np.ones_like(sub), lab, index=idx)
    top = ndimage.maximum(sub, lab, index=idx)
    excess = ndimage.sum(np.clip(sub - base, 0, None), lab, index=idx)
    # The lamp's glint: compact (a broad bright patch is the lit plate mirrored near the rim, not a lamp), as
    # bright as anything on the ball, and of those the one carrying the most light (another ball's glint mirrored
    # in this one can be saturated too, but is far smaller).
    ok = (size <= 0.02 * disc.sum()) & (top >= 0.95 * peak)
    if not ok.any():
        return None
    blob = lab == idx[ok][int(np.argmax(excess[ok]))]
    # Centroid over the blob grown by `halo` pixels, less the local background (the median of a band just
    # outside that, so the bright rim beside a low lamp's glint does not pull it): the highlight's tails carry its
    # sub-pixel position (a half-peak cut would round a two-pixel glint to the pixel grid).
    grown = ndimage.binary_dilation(blob, iterations=halo) & disc
    band = ndimage.binary_dilation(grown, iterations=3) & ~grown & disc
    local = float(np.median(sub[band])) if band.any() else base
    # Weights from a floor at 15 % of the glint over that background: the glint's own tails count, while a
    # faint neighbour (the bright rim, bloom pooled against the limb) does not.
    floor = local + 0.15 * (peak - local)
    w = np.where(grown, np.clip(sub - floor, 0, None), 0.0)
    if w.sum() <= 0:
        return None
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
