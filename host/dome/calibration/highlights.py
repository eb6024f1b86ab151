"""The lamp's specular highlight on each sphere: the compact blob inside the sphere's disc (above half its peak)
that carries the most light, located by the background-subtracted, intensity-weighted centroid of the blob and a
small halo (a clipped highlight is a plateau: its centroid is still its centre), checked against the centre of its
high contour, given an uncertainty from how far the two disagree, and turned into the reflected ray that points at
the lamp."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.ndimage import map_coordinates

from ..optics import pixel_rays, project
from .spheres import Sphere

MERGED_OFF_PX = 1.5   # a blob whose centre is this far from the predicted glint, and elongated, is a merger
FLOOR = 0.15          # tails above this fraction of the glint over the local background count in its centroid
CONTOUR_LEVEL = 0.7   # the contour checked against the centroid: this far from the local background to the peak
AGREE_PX = 0.1        # centroid and contour closer than this: the glint is clean and its centroid is taken
CLEAN_SIGMA_PX = 0.04  # a clean glint's centroid error (rendered glints with blur, noise and bloom: 0.03-0.04 px)


@dataclass
class Glint:
    """A lamp's glint on one ball: where it is, and how well that is known."""
    col: float
    row: float
    sigma_px: float            # its position's standard error (CLEAN_SIGMA_PX, more where the two estimates differ)
    disagreement_px: float     # centroid against the high contour's centre (0: no contour could be traced)
    from_contour: bool         # the contour's centre was taken (the centroid pulled by something beside it)


def predicted_glint(camera: dict, sphere: Sphere, lamp_mm) -> np.ndarray:
    """(col, row) where the glint of a lamp at lamp_mm should be on `sphere`: the point whose normal bisects the
    directions to the camera and to the lamp (fixed-point iteration)."""
    o = np.asarray(camera["position_mm"], dtype=float)
    lamp = np.asarray(lamp_mm, dtype=float)
    n = (o - sphere.centre_mm) / np.linalg.norm(o - sphere.centre_mm)
    for _ in range(40):
        p = sphere.centre_mm + sphere.radius_mm * n
        a, b = lamp - p, o - p
        m = a / np.linalg.norm(a) + b / np.linalg.norm(b)
        n = m / np.linalg.norm(m)
    return project(camera, (sphere.centre_mm + sphere.radius_mm * n)[None])[0]


def highlight(img: np.ndarray, sphere: Sphere, min_contrast: float = 5.0, halo: int = 2, expected=None,
              near_px: float = 8.0) -> Glint | None:
    """The Glint of the highlight on `sphere` in the (H, W) monochrome image, or None when there is none (a dead
    lamp, or the reflection falls outside the ball's visible part).

    Its position: the centroid below, unless the centre of its contour at CONTOUR_LEVEL (between the local
    background and the peak) lies more than AGREE_PX from it — then something bright beside the glint (the lit
    plate mirrored near the rim, a bloom's gradient) has pulled the centroid's tails, which the steep high contour
    barely feels, and the contour's centre is taken. Its sigma_px grows with that disagreement, so the solver
    trusts such a ray less.

    expected: (col, row) where the reference (nominal or previous) lamp position puts the glint. Of the candidate
    blobs, the one nearest it within near_px wins: beside a low lamp's glint the ball can mirror other saturated
    things (the plate lit strongly near that lamp, another ball's glint). Without a candidate that near, or without
    `expected`, the rule below decides."""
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
    compact = size <= 0.02 * disc.sum()
    ok = compact & (top >= 0.95 * peak)
    chosen, from_expected = None, False
    if expected is not None and compact.any():
        com = np.array(ndimage.center_of_mass(np.clip(sub - base, 0, None), lab, index=idx))   # (row, col) local
        dist = np.hypot(com[:, 1] + c0 - expected[0], com[:, 0] + r0 - expected[1])
        near = compact & (dist <= near_px)
        if near.any():
            chosen = idx[near][int(np.argmin(np.where(near, dist, np.inf)[near]))]
            # A glint is round-ish and where predicted (to the reference's error, about a pixel); elongated and
            # off, it has merged with an arc beside it.
            from_expected = _elongation(lab == chosen) > 1.8 and dist[chosen - 1] > MERGED_OFF_PX
    if chosen is None:
        if not ok.any():
            return None
        chosen = idx[ok][int(np.argmax(excess[ok]))]
    blob = lab == chosen
    # Centroid over the glint and its tails, above a floor at 15 % of the glint over the local background (the
    # median of a band just outside it): the tails carry the sub-pixel position (a half-peak cut would round a
    # two-pixel glint to the pixel grid). The window is a disc about the current centroid, the blob's radius plus
    # `halo` pixels, iterated: something bright beside the glint (the rim, a mirrored patch of lit plate) pulls a
    # window grown along the blob's own outline but barely enters a disc about the glint's middle.
    grown = ndimage.binary_dilation(blob, iterations=halo) & disc
    band = ndimage.binary_dilation(grown, iterations=3) & ~grown & disc
    local = float(np.median(sub[band])) if band.any() else base
    plane = background_plane(sub, band, rr, cc)
    under = local if plane is None else plane.at(cc, rr)
    floor = under + FLOOR * (peak - local)
    weight = np.where(disc, np.clip(sub - floor, 0, None), 0.0)
    w = np.where(blob, weight, 0.0)
    if w.sum() <= 0:
        return None
    x, y = (w * cc).sum() / w.sum(), (w * rr).sum() / w.sum()
    rho = np.sqrt(blob.sum() / np.pi) + 1.0
    if from_expected:      # a blob merged with something beside it: start where the glint should be, small disc
        x, y = float(expected[0]), float(expected[1])
        rho = min(rho, 3.0)
    for _ in range(4):
        w = np.where(np.hypot(cc - x, rr - y) <= rho, weight, 0.0)
        if w.sum() <= 0:
            return None
        x, y = (w * cc).sum() / w.sum(), (w * rr).sum() / w.sum()
    x, y = float(x), float(y)
    contour = contour_centre(img, x, y, local, float(top[chosen - 1]), reach=rho + halo + 4)
    if contour is None:
        return Glint(x, y, CLEAN_SIGMA_PX, 0.0, False)
    gap = float(np.hypot(contour[0] - x, contour[1] - y))
    if gap <= AGREE_PX:
        return Glint(x, y, float(np.hypot(CLEAN_SIGMA_PX, gap)), gap, False)
    return Glint(contour[0], contour[1], float(np.hypot(CLEAN_SIGMA_PX, gap)), gap, True)


@dataclass
class Plane:
    """A background sloping across the image: level + slope_col (col - col0) + slope_row (row - row0)."""
    level: float
    slope_col: float
    slope_row: float
    col0: float
    row0: float

    def at(self, cols, rows):
        return self.level + self.slope_col * (cols - self.col0) + self.slope_row * (rows - self.row0)


def background_plane(sub: np.ndarray, band: np.ndarray, rr: np.ndarray, cc: np.ndarray) -> Plane | None:
    """The background under a glint, a Plane fitted to the `band` of pixels about it (rr, cc: their rows and
    columns), or None with too few band pixels. Band pixels far off the plane (a neighbour's glint, the edge of an
    arc) are left out, twice. The mirrored plate and a bloom slope across a glint; a level background would leave
    the slope in the centroid's weights and pull it uphill."""
    if band.sum() < 12:
        return None
    col0, row0 = float(cc[band].mean()), float(rr[band].mean())
    A = np.stack([np.ones(int(band.sum())), cc[band] - col0, rr[band] - row0], 1).astype(float)
    v = sub[band]
    keep = np.ones(len(v), bool)
    for _ in range(2):
        coef, *_ = np.linalg.lstsq(A[keep], v[keep], rcond=None)
        res = v - A @ coef
        keep = np.abs(res) < 3 * (1.4826 * np.median(np.abs(res[keep])) + 1e-6)
        if keep.sum() < 12:
            return None
    return Plane(float(coef[0]), float(coef[1]), float(coef[2]), col0, row0)


def contour_centre(img: np.ndarray, col: float, row: float, background: float, peak: float, reach: float,
                   level: float = CONTOUR_LEVEL, rays: int = 64, step: float = 0.1) -> tuple[float, float] | None:
    """Centre of the glint's contour at `level` between background and peak: along `rays` lines out from
    (col, row) to `reach` pixels, the sub-pixel point where the image first falls below that level; an ellipse
    (conic) fitted to those points, twice from its own centre. A line that never falls below it (it runs into
    something as bright: an arc, the rim) is left out. None with fewer than 16 points or no ellipse."""
    thr = background + level * (peak - background)
    phi = np.linspace(0, 2 * np.pi, rays, endpoint=False)
    ts = np.arange(0.0, reach, step)
    if not (reach + 1 < col < img.shape[1] - reach - 1 and reach + 1 < row < img.shape[0] - reach - 1):
        return None
    for _ in range(2):
        px = col + np.cos(phi)[:, None] * ts
        py = row + np.sin(phi)[:, None] * ts
        prof = map_coordinates(img, [py, px], order=1)
        below = prof < thr
        first = np.argmax(below, axis=1)
        ok = below.any(axis=1) & (first > 0)
        if ok.sum() < 16:
            return None
        k = np.nonzero(ok)[0]
        a, b = prof[k, first[k] - 1], prof[k, first[k]]
        t = ts[first[k] - 1] + (a - thr) / (a - b) * step
        x, y = np.cos(phi[k]) * t, np.sin(phi[k]) * t
        conic, *_ = np.linalg.lstsq(np.stack([x * x, x * y, y * y, x, y], 1), np.ones(len(k)), rcond=None)
        m = np.array([[2 * conic[0], conic[1]], [conic[1], 2 * conic[2]]])
        if np.linalg.det(m) <= 0:            # not an ellipse
            return None
        off = np.linalg.solve(m, [-conic[3], -conic[4]])
        if np.hypot(*off) > reach / 2:
            return None
        col, row = col + off[0], row + off[1]
    return float(col), float(row)


def _elongation(mask: np.ndarray) -> float:
    """sqrt of the ratio of the principal second moments of a pixel mask (1 for a disc)."""
    rr, cc = np.nonzero(mask)
    if len(rr) < 3:
        return 1.0
    ev = np.linalg.eigvalsh(np.cov(np.stack([rr, cc]).astype(float)) + 1e-3 * np.eye(2))
    return float(np.sqrt(ev[1] / ev[0]))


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
