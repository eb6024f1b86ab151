"""The balls' centres refined from the lamps' glints (a bundle adjustment): every glint's reflected ray must pass
through its lamp, so over all the lamps the glints say where each ball is far more precisely than its limb does.

Why: a ball's ray turns by twice its normal's error, and the normal's error is the centre's error over the radius,
so 0.02 mm of centre error on a 25 mm ball turns every ray through that ball by 1.6 mrad: 0.8 mm at the lamp. The
limb is found to that order, but it is biased by what lies beside it (a black plate, a white one, the plate
mirrored in the rim), the same way for every lamp; the glints are not.

The problem: each lamp's position (3 values), each ball's centre on its plane (2; the plane prior holds z) and the
balls' common radius (1: they rest on the plate, so the centres rise with it), fitted to every sighting's angle
between its reflected ray and the direction to its lamp (over that glint's own sigma), with the dome shell as a
prior on the lamps, the limb's direction from the camera as a prior on each ball (LIMB_SIGMA_MM) and the given
diameter as a weak prior on the radius (RADIUS_PRIOR). The radius is in it because the lamps hang on it: a diameter
0.2 % wrong puts them 1.5 mm off, and the glints of many lamps on several balls agree best at the true size.
A robust loss keeps a wrong glint from moving a ball. The lamps' positions are solved again afterwards, lamp by
lamp, from the adjusted balls (solve.py): only the balls are taken from here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LIMB_SIGMA_MM = 0.05       # how far the limb's centre is trusted (its bias on the bench's plates: 0.001-0.1 mm)
MIN_LAMPS = 16             # fewer lamps seen on two balls or more: the glints move the balls by their own noise
                           # more than a limb errs on a grey plate (0.005 mm); the limbs are kept
LOSS_SCALE = 3.0           # sightings beyond this many sigma count less and less (soft L1)
SPREAD_RATIO = 2.0         # a ball whose glints sit this many times further from their lamps than the others' ...
SPREAD_MIN = 1.5           # ... (and over this many of their own sigmas) has its sigmas scaled up by that ratio
RADIUS_PRIOR = 0.01        # the given diameter's weight: known to this share (a larger error the limbs refuse)


@dataclass
class Sighting:
    """One lamp's glint on one ball: the camera ray through the glint and how sure its angle is."""
    lamp: int
    sphere: int                 # index into the balls
    origin_mm: np.ndarray       # (3,) the camera's projection centre
    ray: np.ndarray             # (3,) unit ray from there through the glint
    sigma_rad: float            # the reflected ray's angular standard error (twice the normal's)


@dataclass
class Adjusted:
    centres_mm: np.ndarray      # (S, 3) the balls' centres, refined
    moved_mm: np.ndarray        # (S,) how far each moved from its limb's centre
    spread: np.ndarray          # (S,) each ball's rms sighting residual over its sigmas (about 1: as expected)
    refined: bool               # False: too few lamps, the limbs' centres kept
    noise_scale: float = 1.0    # the glints' sigmas times this fit the residuals (degrees of freedom counted)
    ray_scale: np.ndarray | None = None   # (S,) each ball's sigmas' extra factor: 1, or its spread over the typical
    radius_mm: float | None = None         # the balls' radius the centres belong to (given, or fitted)
    measured_radius_mm: float | None = None    # the radius the glints agree on (None: not fitted)
    measured_radius_sigma_mm: float | None = None   # its standard error


def reflect(origin: np.ndarray, rays: np.ndarray, centres: np.ndarray, radius_mm: float):
    """Where (N, 3) camera rays from (N, 3) origins meet balls at (N, 3) centres, and the (N, 3) unit reflected
    directions there (a ray that misses is taken at its closest point)."""
    oc = origin - centres
    b = (rays * oc).sum(1)
    disc = b * b - ((oc * oc).sum(1) - radius_mm ** 2)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    p = origin + t[:, None] * rays
    n = (p - centres) / radius_mm
    return p, rays - 2 * (rays * n).sum(1)[:, None] * n


def refine_centres(sightings: list[Sighting], centres_mm: np.ndarray, radius_mm: float,
                   lamps_start: dict[int, np.ndarray], shell_radius_mm: float | None, shell_sigma_mm: float,
                   limb_sigma_mm: float = LIMB_SIGMA_MM, fit_radius: bool = True) -> Adjusted:
    """The balls' (S, 3) centres (resting on the plate z = 0: z is the radius) and their common radius refined from
    the sightings, starting from the limbs' centres, the given radius and the lamps nearest their rays (lamps_start
    {lamp: (3,) mm}, nominal or previous positions, where the rays are parallel). fit_radius False: the radius is
    held at radius_mm. A ball whose glints disagree with the others' (SPREAD_RATIO, SPREAD_MIN) has its
    sigmas scaled up by its spread over the typical ball's and the problem is solved again without its pull."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    c0 = np.asarray(centres_mm, float)
    n_s = len(c0)
    by_lamp: dict[int, set] = {}
    for s in sightings:
        by_lamp.setdefault(s.lamp, set()).add(s.sphere)
    lamps = sorted(k for k, balls in by_lamp.items() if len(balls) >= 2 and k in lamps_start)
    if len(lamps) < MIN_LAMPS:
        return Adjusted(c0.copy(), np.zeros(n_s), np.full(n_s, np.nan), False, 1.0, np.ones(n_s), radius_mm)
    col = {k: i for i, k in enumerate(lamps)}
    use = [s for s in sightings if s.lamp in col]
    li = np.array([col[s.lamp] for s in use])
    si = np.array([s.sphere for s in use])
    org = np.array([s.origin_mm for s in use], float)
    ray = np.array([s.ray for s in use], float)
    sig = np.array([s.sigma_rad for s in use], float)
    n_l = len(lamps)
    # the limb gives each ball's direction from the camera: a larger ball sits higher on that line
    slope = np.zeros((n_s, 2))
    for k in range(n_s):
        if (si == k).any():
            u = c0[k] - org[si == k][0]
            slope[k] = u[:2] / u[2]
    ir = 3 * n_l + 2 * n_s                  # the radius's change, the last parameter

    def unpack(theta):
        x = theta[:3 * n_l].reshape(n_l, 3)
        dr = theta[ir] if fit_radius else 0.0
        c = c0.copy()
        c[:, :2] = theta[3 * n_l:ir].reshape(n_s, 2)
        c[:, 2] += dr
        return x, c, radius_mm + dr

    def residuals(theta):
        x, c, rad = unpack(theta)
        p, r = reflect(org, ray, c[si], rad)
        v = x[li] - p
        v /= np.linalg.norm(v, axis=1)[:, None]
        parts = [(np.cross(r, v) / sig[:, None]).ravel()]
        if shell_radius_mm is not None:
            parts.append((np.linalg.norm(x, axis=1) - shell_radius_mm) / shell_sigma_mm)
        parts.append(((c[:, :2] - c0[:, :2] - (rad - radius_mm) * slope) / limb_sigma_mm).ravel())
        if fit_radius:
            parts.append(np.array([(rad - radius_mm) / (RADIUS_PRIOR * radius_mm)]))
        return np.concatenate(parts)

    n_par = ir + (1 if fit_radius else 0)
    rows = 3 * len(use) + (n_l if shell_radius_mm is not None else 0) + 2 * n_s + (1 if fit_radius else 0)
    pattern = lil_matrix((rows, n_par), dtype=int)
    for i, (lk, sk) in enumerate(zip(li, si)):
        pattern[3 * i:3 * i + 3, 3 * lk:3 * lk + 3] = 1
        pattern[3 * i:3 * i + 3, 3 * n_l + 2 * sk:3 * n_l + 2 * sk + 2] = 1
    r0 = 3 * len(use)
    if shell_radius_mm is not None:
        for k in range(n_l):
            pattern[r0 + k, 3 * k:3 * k + 3] = 1
        r0 += n_l
    for k in range(2 * n_s):
        pattern[r0 + k, 3 * n_l + k] = 1
    if fit_radius:
        pattern[:3 * len(use), ir] = 1
        pattern[r0:, ir] = 1
    p0, r0_ = reflect(org, ray, c0[si], radius_mm)
    x0 = np.array([_nearest_point(p0[li == k], r0_[li == k], lamps_start[lamp]) for k, lamp in enumerate(lamps)])
    start = np.concatenate([x0.ravel(), c0[:, :2].ravel()] + ([[0.0]] if fit_radius else []))
    sig0 = sig.copy()
    ball_scale = np.ones(n_s)
    for _ in range(2):
        sig = sig0 * ball_scale[si]
        fit = least_squares(residuals, start, jac_sparsity=pattern, loss="soft_l1", f_scale=LOSS_SCALE,
                            x_scale="jac", method="trf")
        x, c, rad = unpack(fit.x)
        p, r = reflect(org, ray, c[si], rad)
        v = x[li] - p
        v /= np.linalg.norm(v, axis=1)[:, None]
        z = np.linalg.norm(np.cross(r, v), axis=1) / sig0
        spread = np.array([np.sqrt(np.mean(z[si == k] ** 2) / 2) if (si == k).any() else np.nan
                           for k in range(n_s)])
        typical = float(np.nanmedian(spread))
        flagged = spread > np.maximum(SPREAD_MIN, SPREAD_RATIO * typical)
        new_scale = np.where(flagged, spread / typical, 1.0)
        if np.array_equal(new_scale > 1, ball_scale > 1):
            break
        ball_scale = new_scale
    ball_scale = new_scale
    zs = z / ball_scale[si]
    dof = 2 * len(use) - n_par + (n_l if shell_radius_mm is not None else 0) + (1 if fit_radius else 0)
    scale = float(np.sqrt(np.sum(zs ** 2) / 2 / dof)) if dof >= 4 else 1.0
    rad_sigma = None
    if fit_radius:
        jac = fit.jac.toarray() if hasattr(fit.jac, "toarray") else np.asarray(fit.jac)
        cov = np.linalg.pinv(jac.T @ jac)
        rad_sigma = float(np.sqrt(max(cov[ir, ir], 0.0))) * max(scale, 1.0)
    return Adjusted(c, np.linalg.norm(c - c0, axis=1), spread, True, scale, ball_scale, float(rad),
                    float(rad) if fit_radius else None, rad_sigma)


def _nearest_point(points: np.ndarray, dirs: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """The (3,) point nearest the rays in least squares (a lamp's start), or `fallback` when they are parallel."""
    a = sum(np.eye(3) - np.outer(d, d) for d in dirs)
    b = sum((np.eye(3) - np.outer(d, d)) @ q for q, d in zip(points, dirs))
    if np.linalg.cond(a) > 1e8:
        return np.asarray(fallback, float)
    return np.linalg.solve(a, b)
