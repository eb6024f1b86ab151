"""Chrome spheres in a calibration capture: found automatically in the per-pixel maximum of the capture (dark
cores on the brighter matte baseplate), their limbs located to sub-pixel accuracy, and each sphere's 3-D centre
recovered from its limb rays and its known radius.

Limb rays r_i (unit, from the projection centre) all make the same angle a with the direction d to the sphere's
centre: d . r_i = cos a. With u = d / cos a that is the linear system u . r_i = 1 (least squares in u), so the
direction and the angle come out in closed form; the distance is then R / sin a.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skimage import measure

from ..optics import pixel_rays, project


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


def find_spheres(target_image: np.ndarray, camera: dict, radius_mm: float, expected: int | None = None,
                 plane_prior: bool = True) -> list[Sphere]:
    """Spheres in the (H, W) monochrome target image of the capture (calibrate.target_image: the maximum over its
    lit frames), largest first (at most `expected`).

    A chrome ball on a lit plate is not a dark disc: its middle mirrors the dark dome, but its outer part mirrors
    the plate (a ring at the ball's reflectance times the plate), so the dark core ends at about 0.7 of the radius.
    The core only finds the ball; the limb is then searched for as the outward step from that ring to the plate
    along rays around the limb the known radius predicts, and fitted (limb_fit).

    plane_prior: the balls rest on the baseplate (z = 0), so a centre lies on the plane z = radius; its depth
    then comes from that plane, and the limb's own depth estimate is kept as a check."""
    img = np.asarray(target_image, dtype=np.float64)
    plate = np.median(img)
    dark = img < 0.5 * plate
    labels = measure.label(dark)
    regions = sorted(measure.regionprops(labels), key=lambda r: -r.area)
    cam_o = np.asarray(camera["position_mm"], dtype=float)
    r_px = radius_mm * camera["fx"] / (cam_o[2] - radius_mm)
    min_area = 0.15 * np.pi * r_px ** 2
    out = []
    for reg in regions:
        if reg.area < min_area or (expected is not None and len(out) >= expected):
            continue
        rc, cc = reg.centroid
        d = pixel_rays(camera, [cc], [rc])[0]
        centre = cam_o + (radius_mm - cam_o[2]) / d[2] * d
        fit = None
        for _ in range(3):
            fit = limb_fit(img, camera, centre, radius_mm)
            if fit is None:
                break
            d, cos_a, rays, ang = fit
            centre = cam_o + (radius_mm - cam_o[2]) / d[2] * d
        if fit is None:
            continue
        sin_a = np.sqrt(max(1.0 - cos_a ** 2, 1e-12))
        depth = radius_mm / sin_a
        if not plane_prior:
            centre = cam_o + depth * d
        cpx = project(camera, cam_o + d)[0]
        limb_px = project(camera, cam_o + rays)
        out.append(Sphere(index=len(out), centre_px=(float(cpx[0]), float(cpx[1])),
                          radius_px=float(np.mean(np.hypot(*(limb_px - cpx).T))), centre_mm=centre,
                          radius_mm=radius_mm, limb_rms_px=float(np.sqrt(np.mean(ang ** 2)) * camera["fx"]),
                          depth_from_limb_mm=float(depth)))
    if not out:
        raise SphereError("no sphere found: the capture shows no dark disc on the baseplate — check the target "
                          "is in view and the exposure")
    return out


def limb_fit(img: np.ndarray, camera: dict, centre_mm: np.ndarray, radius_mm: float, samples: int = 240,
             window: tuple = (0.85, 1.2), step_px: float = 0.2):
    """One refinement of a ball's limb: along `samples` image lines through the limb predicted for a ball at
    centre_mm, the sub-pixel position of the strongest outward brightening (ring -> plate) between window[0] and
    window[1] times the predicted radius; then the cone fit u . r = 1 on those limb rays, 3-sigma outliers out.
    Returns (unit direction to the centre, cos of the cone's half-angle, limb rays (N, 3), angle residuals) or
    None when too few limb points were found."""
    from scipy.ndimage import map_coordinates

    o = np.asarray(camera["position_mm"], dtype=float)
    v = np.asarray(centre_mm, dtype=float) - o
    dist = np.linalg.norm(v)
    d = v / dist
    sin_a = radius_mm / dist
    cos_a = np.sqrt(1 - sin_a ** 2)
    e1 = np.cross(d, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    phi = np.linspace(0, 2 * np.pi, samples, endpoint=False)
    rim = cos_a * d + sin_a * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    cpx = project(camera, (o + d)[None])[0]
    limb = project(camera, o + rim)
    radial = limb - cpx
    rad = np.linalg.norm(radial, axis=1)
    unit = radial / rad[:, None]
    ts = np.arange(window[0], window[1], step_px / rad.mean())
    pts = cpx + (rad[:, None, None] * ts[None, :, None]) * unit[:, None, :]      # (samples, T, 2) col, row
    prof = map_coordinates(img, [pts[..., 1], pts[..., 0]], order=1, mode="nearest")
    grad = np.gradient(prof, axis=1)
    k = np.argmax(grad, axis=1)
    ok = (k > 0) & (k < len(ts) - 1)
    strength = grad[np.arange(samples), k]
    ok &= strength > 0.25 * np.median(strength)
    idx = np.where(ok)[0]
    if len(idx) < 12:
        return None
    g0, g1, g2 = grad[idx, k[idx] - 1], grad[idx, k[idx]], grad[idx, k[idx] + 1]
    den = g0 - 2 * g1 + g2
    frac = np.where(np.abs(den) > 1e-12, 0.5 * (g0 - g2) / den, 0.0)
    t_edge = ts[k[idx]] + np.clip(frac, -1, 1) * (ts[1] - ts[0])
    edge = cpx + (rad[idx] * t_edge)[:, None] * unit[idx]
    rays = pixel_rays(camera, edge[:, 0], edge[:, 1])
    keep = np.ones(len(rays), bool)
    for _ in range(3):
        u, *_ = np.linalg.lstsq(rays[keep], np.ones(keep.sum()), rcond=None)
        ca = 1.0 / np.linalg.norm(u)
        dd = u * ca
        ang = np.arccos(np.clip(rays @ dd, -1, 1)) - np.arccos(ca)
        mad = 1.4826 * np.median(np.abs(ang[keep])) + 1e-9
        new = np.abs(ang) <= 3 * mad
        if new.sum() < 12 or np.array_equal(new, keep):
            break
        keep = new
    return dd, ca, rays[keep], ang[keep]
