"""Chrome spheres in a calibration capture: found automatically in the per-pixel maximum of the capture by their
limbs (circles of the expected size, brighter or darker than the plate), the limbs located to sub-pixel accuracy,
and each sphere's 3-D centre recovered from its limb rays and its known radius.

Limb rays r_i (unit, from the projection centre) all make the same angle a with the direction d to the sphere's
centre: d . r_i = cos a. With u = d / cos a that is the linear system u . r_i = 1 (least squares in u), so the
direction and the angle come out in closed form; the distance is then R / sin a.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
                 plane_prior: bool = True, hints: list | None = None, notes: list | None = None) -> list[Sphere]:
    """Spheres in the (H, W) monochrome target image of the capture (calibrate.target_image: the maximum over its
    lit frames), strongest first (at most `expected`).

    A ball is found by its limb, not by its brightness: on a lit grey or white plate the ball's middle mirrors the
    dark dome and is darker than the plate, on a black plate (or under a lit dome interior) it is brighter. The
    candidates are circles of about the radius the plane prior predicts in the edges of the image's logarithm
    (candidates: a circle Hough transform), or the pixel positions in `hints`; each limb is then searched for as
    the step between the ball's rim and the plate, of whichever sign it has there, along rays around the limb the
    known radius predicts, and fitted (limb_fit). A ball whose limb reaches the frame's edge is left out, and
    said so in `notes` (a list the caller reads), as is any candidate whose limb does not fit.

    plane_prior: the balls rest on the baseplate (z = 0), so a centre lies on the plane z = radius; its depth
    then comes from that plane, and the limb's own depth estimate is kept as a check."""
    img = np.asarray(target_image, dtype=np.float64)
    notes = notes if notes is not None else []
    cam_o = np.asarray(camera["position_mm"], dtype=float)
    r_px = radius_mm * camera["fx"] / (cam_o[2] - radius_mm)
    starts = ([_near(img, float(c), float(r), r_px) for c, r in hints] if hints else
              [(c, r) for c, r, _ in candidates(img, r_px, expected)])
    out = []
    for cc, rc in starts:
        if expected is not None and len(out) >= expected:
            break
        edge = 1.02 * r_px + 2                       # the whole limb in the frame
        if not (edge <= cc <= img.shape[1] - 1 - edge and edge <= rc <= img.shape[0] - 1 - edge):
            notes.append(f"the ball at pixel ({cc:.0f}, {rc:.0f}) is partly outside the frame: left out; move it "
                         "inward")
            continue
        if any(np.hypot(cc - o.centre_px[0], rc - o.centre_px[1]) < r_px for o in out):
            continue                                  # (the same ball again)
        d0 = pixel_rays(camera, [cc], [rc])[0]
        fit = None
        for polarity in (1.0, -1.0):      # the plate brighter than the ball's rim, or darker: the limb fits one
            trial = _refined(img, camera, cam_o + (radius_mm - cam_o[2]) / d0[2] * d0, radius_mm, polarity)
            if trial is not None and (fit is None or _rms(trial) < _rms(fit)):
                fit = trial
        if fit is not None:
            d, cos_a, rays, ang = fit
            centre = cam_o + (radius_mm - cam_o[2]) / d[2] * d
        if fit is None:
            notes.append(f"a circle at pixel ({cc:.0f}, {rc:.0f}) has no limb that fits a ball of {radius_mm:g} mm: "
                         "left out")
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
    out = _reject_bad_limbs(out, notes)
    if plane_prior:
        out = _check_depths(out, cam_o, radius_mm, notes)
    if not out:
        raise SphereError("no sphere found: the capture shows no ball's limb on the baseplate — check the target "
                          "is in view, the exposure, and the ball diameter given"
                          + ("; " + "; ".join(notes) if notes else "")
                          + (" (or point at them: --sphere-hint X,Y;X,Y in pixels)" if not hints else ""))
    return out


LIMB_RMS_MAX_PX = 1.0       # a limb further than this from its circle (rms) is not a clean ball's ...
LIMB_RMS_RATIO = 3.0        # ... when it is also this many times the cleanest ball's: it is left out
LIMB_RMS_LIMIT_PX = 1.5     # and past this, whatever the others (clean limbs fit to 0.1-0.3 px)


def _reject_bad_limbs(found: list[Sphere], notes: list) -> list[Sphere]:
    """The balls whose limb fits its circle: one whose limb points lie over LIMB_RMS_MAX_PX from it (rms) and over
    LIMB_RMS_RATIO times the cleanest ball's, or over LIMB_RMS_LIMIT_PX, is left out (an edge inside the ball taken
    for its limb: a lit dome's horizon in the mirror, a neighbour touching it), said in `notes`; renumbered. A lone
    ball is judged by the first limit alone."""
    if not found:
        return found
    best = min(s.limb_rms_px for s in found)
    limit = min(LIMB_RMS_LIMIT_PX, max(LIMB_RMS_MAX_PX, LIMB_RMS_RATIO * best if len(found) > 1 else 0.0))
    return _left_out(found, notes, lambda s: None if s.limb_rms_px <= limit else (
        f"its limb fits a circle to {s.limb_rms_px:.2f} px rms (the cleanest ball {best:.2f} px), so its centre "
        "cannot be trusted: an edge inside it was taken for its limb (a lit dome's horizon in the mirror on a dark "
        "plate, a ball touching it) — a grey card under the balls helps"))


def _left_out(found: list[Sphere], notes: list, why) -> list[Sphere]:
    """The balls for which why(ball) is None, renumbered; of each other one, "the ball at pixel (x, y) was left
    out: <why>" in `notes`."""
    keep = []
    for s in found:
        reason = why(s)
        if reason is None:
            keep.append(s)
        else:
            notes.append(f"the ball at pixel ({s.centre_px[0]:.0f}, {s.centre_px[1]:.0f}) was left out: {reason}")
    for i, s in enumerate(keep):
        s.index = i
    return keep


SIZE_LIMIT = 0.01           # a ball whose limb says it is this much larger or smaller (relative) than given ...
SIZE_LIMIT_PX = 0.6         # ... or, at a low resolution, more than this many pixels in radius, is not as assumed


def size_errors(found: list[Sphere], cam_o: np.ndarray) -> np.ndarray:
    """Per ball, how much larger (+) or smaller (-) than the diameter given the limb says it is, relative: the
    limb's depth over the plane prior's, less one (a ball of radius R seen under the limb's angle is at R / sin a;
    the plane prior puts it at z = R)."""
    return np.array([s.depth_from_limb_mm / np.linalg.norm(s.centre_mm - cam_o) - 1 for s in found])


def _check_depths(found: list[Sphere], cam_o: np.ndarray, radius_mm: float, notes: list) -> list[Sphere]:
    """The depth check: every ball's limb against the plane prior. When they all disagree alike, the diameter
    given (or the camera's height) is wrong and every lamp would come out millimetres off: refused, with the
    diameter the limbs measure. A single ball that disagrees with the rest does not rest on the plate as the others
    do (on a stand, or another size): left out, said in `notes`; renumbered."""
    if not found:
        return found
    err = size_errors(found, cam_o)
    limit = max(SIZE_LIMIT, SIZE_LIMIT_PX / float(np.median([s.radius_px for s in found])))
    typical = float(np.median(err))
    if abs(typical) > limit:
        measured = 2 * radius_mm / (1 + typical)
        raise SphereError(
            f"the balls' limbs say they are {abs(typical):.1%} {'smaller' if typical > 0 else 'larger'} than "
            f"{2 * radius_mm:g} mm across (about {measured:.1f} mm): every lamp would come out millimetres off. "
            "Check the ball diameter given (--sphere-diameter-mm) and the camera's height above the baseplate "
            "in the camera model")
    off = {id(s): e - typical for s, e in zip(found, err)}
    return _left_out(found, notes, lambda s: None if abs(off[id(s)]) <= limit else (
        f"its limb puts it {abs(off[id(s)]) * np.linalg.norm(s.centre_mm - cam_o):.0f} mm "
        f"{'further' if off[id(s)] > 0 else 'nearer'} than the baseplate does (the other balls agree with it): it "
        "does not rest on the plate, or is not of the diameter given"))


def candidates(img: np.ndarray, r_px: float, expected: int | None = None) -> list[tuple[float, float, float]]:
    """Circles of radius 0.8-1.2 r_px in the (H, W) image: [(col, row, score)], best first; score is the share
    of the circle's perimeter on an edge (at least 0.3). The image's logarithm is edged (Canny), so a limb counts by
    its contrast, bright ball on dark plate or dark on bright alike; it is searched at a scale where the radius is
    about 20 pixels."""
    from skimage.feature import canny
    from skimage.transform import downscale_local_mean, hough_circle, hough_circle_peaks

    f = max(1, int(r_px // 20))
    small = downscale_local_mean(img, (f, f)) if f > 1 else img
    floor = max(float(np.percentile(small, 5)), 1e-4)
    edges = canny(np.log(np.maximum(small, floor)), sigma=1.5, low_threshold=0.05, high_threshold=0.15)
    radii = np.arange(max(3, int(0.8 * r_px / f)), int(np.ceil(1.2 * r_px / f)) + 1)
    acc = hough_circle(edges, radii, normalize=True)
    best = max(expected or 0, 8)
    _, cx, cy, _ = hough_circle_peaks(acc, radii, min_xdistance=int(r_px / f), min_ydistance=int(r_px / f),
                                      threshold=0.3, total_num_peaks=3 * best)
    if not len(cx):
        return []
    cx, cy = np.asarray(cx, dtype=int), np.asarray(cy, dtype=int)
    scores = acc.max(axis=0)[cy, cx]
    order = np.argsort(-scores)
    return [(float((cx[i] + 0.5) * f - 0.5), float((cy[i] + 0.5) * f - 0.5), float(scores[i])) for i in order]


def _near(img: np.ndarray, col: float, row: float, r_px: float) -> tuple[float, float]:
    """A hint made good: the best circle of the ball's size within two radii of (col, row), else the hint."""
    c0, r0 = int(max(0, col - 3 * r_px)), int(max(0, row - 3 * r_px))
    crop = img[r0:int(row + 3 * r_px) + 1, c0:int(col + 3 * r_px) + 1]
    if min(crop.shape) < 2 * r_px:
        return col, row
    for c, r, _ in candidates(crop, r_px, 1):
        if np.hypot(c + c0 - col, r + r0 - row) <= 2 * r_px:
            return c + c0, r + r0
    return col, row


def _refined(img, camera, centre, radius_mm, polarity, passes: int = 3):
    """limb_fit from `centre`, then again from each fit's centre (on the plane prior), `passes` times."""
    o = np.asarray(camera["position_mm"], dtype=float)
    fit = None
    for _ in range(passes):
        got = limb_fit(img, camera, centre, radius_mm, polarity=polarity)
        if got is None:
            return fit
        fit = got
        centre = o + (radius_mm - o[2]) / fit[0][2] * fit[0]
    return fit


def _rms(fit) -> float:
    return float(np.sqrt(np.mean(fit[3] ** 2)))


def limb_fit(img: np.ndarray, camera: dict, centre_mm: np.ndarray, radius_mm: float, samples: int = 240,
             window: tuple = (0.85, 1.2), step_px: float = 0.2, polarity: float = 1.0):
    """One refinement of a ball's limb: along `samples` image lines through the limb predicted for a ball at
    centre_mm, the sub-pixel position of the strongest outward brightening (ring -> plate; with polarity -1 the
    strongest darkening) between window[0] and window[1] times the predicted radius; then the cone fit u . r = 1
    on those limb rays, 3-sigma outliers out.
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
    grad = polarity * np.gradient(prof, axis=1)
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
