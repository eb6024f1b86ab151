"""Chrome spheres in a calibration capture: found automatically in the per-pixel median of the capture (dark discs
on the brighter matte baseplate), their limbs traced to sub-pixel accuracy, and each sphere's 3-D centre recovered
from its limb rays and its known radius.

Limb rays r_i (unit, from the projection centre) all make the same angle a with the direction d to the sphere's
centre: d . r_i = cos a. With u = d / cos a that is the linear system u . r_i = 1 (least squares in u), so the
direction and the angle come out in closed form; the distance is then R / sin a.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skimage import measure

from .camera import pixel_rays, project


@dataclass
class Sphere:
    index: int
    centre_px: tuple             # (col, row) of the limb's centre in the image
    radius_px: float
    centre_mm: np.ndarray        # (3,) dome frame
    radius_mm: float
    limb_rms_px: float           # how far the limb points lie from the fitted circle
    depth_from_limb_mm: float    # camera-to-centre distance measured from the limb (checks the plane prior)


class SphereError(ValueError):
    pass


def find_spheres(mean_image: np.ndarray, camera: dict, radius_mm: float, expected: int | None = None,
                 plane_prior: bool = True) -> list[Sphere]:
    """Spheres in the (H, W) monochrome median of the capture over its lamps, largest first (at most `expected`).

    plane_prior: the balls rest on the baseplate (z = 0), so a centre lies on the plane z = radius; its depth
    then comes from that plane, and the limb's own depth estimate is kept as a check."""
    img = np.asarray(mean_image, dtype=np.float64)
    plate = np.median(img)
    dark = img < 0.5 * plate
    labels = measure.label(dark)
    regions = sorted(measure.regionprops(labels), key=lambda r: -r.area)
    min_area = 0.2 * np.pi * (radius_mm * camera["fx"] / camera["position_mm"][2]) ** 2
    out = []
    cam_o = np.asarray(camera["position_mm"], dtype=float)
    for reg in regions:
        if reg.area < min_area or (expected is not None and len(out) >= expected):
            continue
        r0, c0, r1, c1 = reg.bbox
        pad = 4
        r0, c0 = max(r0 - pad, 0), max(c0 - pad, 0)
        r1, c1 = min(r1 + pad, img.shape[0]), min(c1 + pad, img.shape[1])
        sub = img[r0:r1, c0:c1]
        inside = np.median(img[labels == reg.label])
        contours = measure.find_contours(sub, (plate + inside) / 2)
        if not contours:
            continue
        limb = max(contours, key=len)
        rows, cols = limb[:, 0] + r0, limb[:, 1] + c0
        rays = pixel_rays(camera, cols, rows)
        u, *_ = np.linalg.lstsq(rays, np.ones(len(rays)), rcond=None)
        cos_a = 1.0 / np.linalg.norm(u)
        d = u * cos_a
        sin_a = np.sqrt(max(1.0 - cos_a ** 2, 1e-12))
        depth = radius_mm / sin_a
        if plane_prior:
            t = (radius_mm - cam_o[2]) / d[2]
            centre = cam_o + t * d
        else:
            centre = cam_o + depth * d
        # Limb quality in pixels: the angle residual times the focal length.
        ang = np.arccos(np.clip(rays @ d, -1, 1)) - np.arccos(cos_a)
        cc, rc = project(camera, np.asarray(camera["position_mm"], float) + d)[0]
        out.append(Sphere(index=len(out), centre_px=(float(cc), float(rc)),
                          radius_px=float(np.mean(np.hypot(cols - cc, rows - rc))), centre_mm=centre,
                          radius_mm=radius_mm, limb_rms_px=float(np.sqrt(np.mean(ang ** 2)) * camera["fx"]),
                          depth_from_limb_mm=float(depth)))
    if not out:
        raise SphereError("no sphere found: the capture shows no dark disc on the baseplate — check the target "
                          "is in view and the exposure")
    return out
