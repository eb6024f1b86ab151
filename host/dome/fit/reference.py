"""A straightforward vectorised numpy version of step 1 (the paper's fixed cumulative band, far or near light):
the yardstick the compiled kernels are benchmarked and cross-checked against. Not used for real fitting."""
from __future__ import annotations

import numpy as np

from ..colour import REC709_LUMA


def light_vectors(shape, geom, row0: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel unit light vectors (H, W, K, 3) and falloff factors (H, W, K) for a LightGeometry, for the rows
    row0 ... row0 + H of the image."""
    H, W = shape
    K = len(geom.lamps)
    if not geom.near:
        L = np.broadcast_to(geom.lamps, (H, W, K, 3))
        return L, np.ones((H, W, K))
    G = geom.vector()
    fx, fy, cx, cy, ox, oy, oz, pz, dref = G[1:10]
    r, c = np.mgrid[row0:row0 + H, 0:W].astype(np.float64)
    t = oz - pz
    p = np.stack([ox + (c - cx) / fx * t, oy - (r - cy) / fy * t, np.full_like(r, pz)], axis=-1)
    d = geom.lamps[None, None, :, :] - p[:, :, None, :]
    dist = np.linalg.norm(d, axis=-1)
    return d / dist[..., None], (dist / dref) ** 2


def bounded_regression(pix: np.ndarray, L: np.ndarray, fall: np.ndarray, lo: float = 0.1, hi: float = 0.2,
                       weights=REC709_LUMA, pool: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Normals (H, W, 3) and monochrome albedo (H, W) by the fixed cumulative band.

    pix: (H, W, K, 3) linear RGB; L: (H, W, K, 3) unit light vectors; fall: (H, W, K) falloff factors.
    pool=3 pools each pixel's 3x3 neighbourhood into one regression (9K samples, the centre's light vectors)."""
    m = (pix * np.asarray(weights, dtype=np.float32)).sum(axis=-1) * fall          # (H, W, K)
    Lp = L
    if pool == 3:
        H, W, K = m.shape
        pad = np.pad(m, ((1, 1), (1, 1), (0, 0)), mode="edge")
        m = np.concatenate([pad[1 + dr:1 + dr + H, 1 + dc:1 + dc + W] for dr in (-1, 0, 1) for dc in (-1, 0, 1)],
                           axis=-1)                                                  # (H, W, 9K)
        Lp = np.concatenate([L] * 9, axis=2)
    order = np.argsort(m, axis=-1)
    ms = np.take_along_axis(m, order, axis=-1)
    Ls = np.take_along_axis(Lp, order[..., None], axis=2)
    total = ms.clip(min=0).sum(axis=-1, keepdims=True)
    cum = np.cumsum(ms.clip(min=0), axis=-1) / np.where(total > 0, total, 1)
    w = ((cum >= lo) & (cum <= hi)).astype(np.float64)                               # (H, W, S)
    A = np.einsum("hws,hwsi,hwsj->hwij", w, Ls, Ls)
    y = np.einsum("hws,hws,hwsi->hwi", w, ms, Ls)
    ok = np.linalg.det(A) > 1e-9
    A[~ok] = np.eye(3)
    b = np.linalg.solve(A, y[..., None])[..., 0]
    rho = np.linalg.norm(b, axis=-1)
    n = np.where((ok & (rho > 0))[..., None], b / np.where(rho > 0, rho, 1)[..., None], 0.0)
    return n, np.where(ok, rho, 0.0)
