"""A lamp's centroid from its reflected rays: the point nearest all rays in least squares (near light: the rays
meet at the lamp, not at infinity), with the dome shell as a soft prior (every lamp sits on a sphere of known
radius), outlier rejection, a residual and a covariance -> 95 % bound in mm."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CHI2_3D_95 = 7.815      # 95 % quantile of chi-square with 3 degrees of freedom
OFF_SHELL_SIGMAS = 4.0  # a lamp whose rays alone put it this many sigmas off the shell is solved without the prior
SHELL_SIGMA_MM = 2 / 3 ** 0.5   # lamp mounts on the shell to +-2 mm: uniform, so sigma = 2 / sqrt(3)


@dataclass
class LampSolution:
    position_mm: np.ndarray
    residual_mm: float          # rms distance of the used rays from the position
    bound95_mm: float           # radius of the 95 % confidence ellipsoid's longest axis
    rays_used: int
    rays_rejected: int
    off_shell_mm: float | None = None   # where the rays alone put the lamp off the shell (+: outside) beyond what
                                        # the rays and the mounts allow: solved without the shell prior; else None


class LampError(ValueError):
    pass


def solve_lamp(points: np.ndarray, dirs: np.ndarray, shell_radius_mm: float | None = None,
               shell_sigma_mm: float = SHELL_SIGMA_MM, ray_sigma_mm: float | None = None, reject: float = 3.0,
               start: np.ndarray | None = None, ray_sigmas_mm: np.ndarray | None = None) -> LampSolution:
    """points, dirs: (N, 3) ray origins on the spheres and unit directions. shell: |X| = radius +- sigma about the
    dome frame's origin. ray_sigma_mm: the expected distance of a ray from the lamp (default: from the residuals).
    ray_sigmas_mm: (N,) each ray's own expected distance (a clean glint's ray is trusted more than one beside a
    mirrored arc); the rays are weighted by them, an outlier is judged by its distance over its own sigma, and they
    are scaled up together when the rays disagree by more than they say (never down).
    Needs two rays at least (three if the shell prior is off and the rays are nearly parallel)."""
    P, D = np.asarray(points, float), np.asarray(dirs, float)
    D = D / np.linalg.norm(D, axis=1, keepdims=True)
    use = np.ones(len(P), bool)
    if len(P) < 2:
        raise LampError(f"{len(P)} usable ray(s): at least two spheres must show this lamp's highlight")
    rel = np.ones(len(P)) if ray_sigmas_mm is None else np.asarray(ray_sigmas_mm, float)
    X = _intersect(P, D, use, shell_radius_mm, shell_sigma_mm, rel, start)
    for _ in range(3):
        dist = _ray_distances(P, D, X) / rel
        med = np.median(dist[use])
        keep = dist <= max(reject * 1.4826 * med, 0.05 if ray_sigmas_mm is None else 1.0)
        if keep.sum() < 2 or np.array_equal(keep, use):
            break
        use = keep
        X = _intersect(P, D, use, shell_radius_mm, shell_sigma_mm, rel, X)
    dist = _ray_distances(P, D, X)[use]
    resid = float(np.sqrt(np.mean(dist ** 2)))
    spread = _spread(dist / rel[use])
    if ray_sigmas_mm is not None:
        sigma = rel * max(spread, 1.0)
    else:
        sigma = rel * (ray_sigma_mm if ray_sigma_mm is not None else max(spread, 0.05))
    X = _intersect(P, D, use, shell_radius_mm, shell_sigma_mm, sigma, X)
    A = _information(D[use], X, shell_radius_mm, shell_sigma_mm, sigma[use])
    off = _off_shell(P, D, use, shell_radius_mm, shell_sigma_mm, rel, X) if shell_radius_mm is not None else None
    if off is not None:
        X, A, off_mm = off
    cov = np.linalg.inv(A)
    bound = float(np.sqrt(CHI2_3D_95 * np.linalg.eigvalsh(cov).max()))
    return LampSolution(position_mm=X, residual_mm=resid, bound95_mm=bound, rays_used=int(use.sum()),
                        rays_rejected=int((~use).sum()), off_shell_mm=None if off is None else off_mm)


def _off_shell(P, D, use, shell_r, shell_s, rel, X):
    """The prior's check: the rays alone (where they cross at an angle that fixes the radial direction) against
    the shell. When they put the lamp further off it than their radial sigma and the mounts' allow together
    (a flash unit mounted deeper or shallower, a bracket bent), the prior would pull the lamp onto a shell it is
    not on: then (X, information, offset mm) of the rays alone; None when the lamp sits on the shell."""
    A = _information(D[use], X, None, shell_s, rel[use])
    if use.sum() < 2 or np.linalg.cond(A) > 1e8:
        return None
    Xr = _intersect(P, D, use, None, shell_s, rel, X)
    # (the rays' sigmas as they fit their own crossing: at X, pulled by the prior, they were scaled up by it)
    sigma = rel * max(_spread(_ray_distances(P, D, Xr)[use] / rel[use]), 1.0)
    A = _information(D[use], Xr, None, shell_s, sigma[use])
    u = Xr / np.linalg.norm(Xr)
    offset = float(np.linalg.norm(Xr) - shell_r)
    if offset ** 2 <= OFF_SHELL_SIGMAS ** 2 * (u @ np.linalg.inv(A) @ u + shell_s ** 2):
        return None
    return Xr, A, offset


def _spread(z):
    """How far the rays pass from their point, in their own sigmas (rms, with one degree of freedom taken)."""
    return float(np.sqrt(np.mean(z ** 2) * len(z) / max(len(z) - 1, 1)))


def _ray_distances(P, D, X):
    v = X - P
    return np.linalg.norm(v - (v * D).sum(1)[:, None] * D, axis=1)


def _information(D, X, shell_r, shell_s, sigma):
    """Fisher information of X: each ray constrains the two directions across it (by its own sigma); the shell
    the radial one."""
    A = sum((np.eye(3) - np.outer(d, d)) / s ** 2 for d, s in zip(D, sigma))
    if shell_r is not None:
        u = X / np.linalg.norm(X)
        A = A + np.outer(u, u) / shell_s ** 2
    return A


def _intersect(P, D, use, shell_r, shell_s, sigma, start):
    """Gauss-Newton on sum |(I - d d^T)(X - p)|^2 / sigma_i^2 + ((|X| - R) / s)^2 (sigma: (N,) per ray)."""
    Pu, Du, Su = P[use], D[use], np.asarray(sigma, float)[use]
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for p, d, sg in zip(Pu, Du, Su):
        M = (np.eye(3) - np.outer(d, d)) / sg ** 2
        A += M
        b += M @ p
    if shell_r is None:
        if np.linalg.cond(A) > 1e8:
            raise LampError("the rays are (nearly) parallel: the lamp's position is undetermined")
        return np.linalg.solve(A, b)
    X = np.linalg.lstsq(A, b, rcond=None)[0] if start is None else np.asarray(start, float)
    if np.linalg.norm(X) < 1e-6:
        X = np.array([0.0, 0.0, shell_r])
    for _ in range(10):
        nX = np.linalg.norm(X)
        u = X / nX
        H = A + np.outer(u, u) / shell_s ** 2
        g = (A @ X - b) + u * (nX - shell_r) / shell_s ** 2
        step = np.linalg.solve(H, g)
        X = X - step
        if np.linalg.norm(step) < 1e-6:
            break
    return X
