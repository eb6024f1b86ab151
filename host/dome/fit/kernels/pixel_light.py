"""The light geometry at one pixel: its surface point through the pinhole, and each lamp's unit vector, falloff and the
view vector there (near light), or the lamps' directions (far light)."""
from __future__ import annotations

import math

from numba import njit

from .layout import FAST


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def pinhole_point(r, c, G):
    """The surface point (mm, plane z = G[8]) seen by pixel (r, c) through the pinhole model of G, looking down."""
    fx, fy, cx, cy = G[1], G[2], G[3], G[4]
    ox, oy, oz, pz = G[5], G[6], G[7], G[8]
    t = oz - pz
    return ox + (c - cx) / fx * t, oy - (r - cy) / fy * t, pz


@njit(cache=True, fastmath=FAST, error_model="numpy")
def pixel_geometry(px, py, pz, G, lamps, K, L, fall, v):
    """Unit light vectors L (3, K) (a column per lamp: the sample loops read contiguous rows, which vectorises
    where (K, 3) rows did not), falloff factors (d/d_ref)^2 and the unit view vector at surface point (px, py, pz)
    for near light (G[0] > 0.5: the camera's projection centre G[5:8]); the lamps' directions for far light.
    lamps: (3, K), a row per coordinate (for the same reason)."""
    if G[0] > 0.5:
        ox, oy, oz, dref = G[5], G[6], G[7], G[9]
        vx, vy, vz = ox - px, oy - py, oz - pz
        vn = math.sqrt(vx * vx + vy * vy + vz * vz)
        v[0], v[1], v[2] = vx / vn, vy / vn, vz / vn
        idref2 = 1.0 / (dref * dref)
        for k in range(K):
            dx, dy, dz = lamps[0, k] - px, lamps[1, k] - py, lamps[2, k] - pz
            d2 = dx * dx + dy * dy + dz * dz
            inv = 1.0 / math.sqrt(d2)
            L[0, k], L[1, k], L[2, k] = dx * inv, dy * inv, dz * inv
            fall[k] = d2 * idref2
    else:
        v[0], v[1], v[2] = 0.0, 0.0, 1.0
        for k in range(K):
            L[0, k], L[1, k], L[2, k] = lamps[0, k], lamps[1, k], lamps[2, k]
            fall[k] = 1.0
