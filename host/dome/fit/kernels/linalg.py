"""Small dense solves shared by the kernels: the symmetric 2x2 and 3x3 systems, least squares of m = L^T b over selected
samples, a fast arccos."""
from __future__ import annotations

import math

from numba import njit

from .layout import DEG, FAST


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def solve3(a00, a01, a02, a11, a12, a22, y0, y1, y2, out):
    """Solve the symmetric 3x3 system; returns False when it is (nearly) singular."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    # det <= a00*a11*a22 for a positive definite matrix (Hadamard); far below it means (nearly) dependent columns.
    hd = a00 * a11 * a22
    if not hd > 0.0 or det <= 1e-8 * hd:
        return False
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    idet = 1.0 / det
    out[0] = (c00 * y0 + c01 * y1 + c02 * y2) * idet
    out[1] = (c01 * y0 + c11 * y1 + c12 * y2) * idet
    out[2] = (c02 * y0 + c12 * y1 + c22 * y2) * idet
    return True


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def solve2(a00, a01, a11, y0, y1, out):
    """Solve the symmetric 2x2 system; returns False when it is (nearly) singular."""
    det = a00 * a11 - a01 * a01
    if not (a00 * a11 > 0.0 and det > 1e-10 * a00 * a11):
        return False
    out[0] = (a11 * y0 - a01 * y1) / det
    out[1] = (a00 * y1 - a01 * y0) / det
    return True


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def acos_deg(x):
    """arccos in degrees, |error| < 2e-6 deg (Abramowitz & Stegun 4.4.46; several times cheaper than libm's)."""
    x = min(1.0, max(-1.0, x))
    a = abs(x)
    p = (((((((-0.0012624911 * a + 0.0066700901) * a - 0.0170881256) * a + 0.0308918810) * a - 0.0501743046) * a
           + 0.0889789874) * a - 0.2145988016) * a + 1.5707963050)
    r = math.sqrt(1.0 - a) * p
    return (r if x >= 0.0 else math.pi - r) * DEG


@njit(cache=True, fastmath=FAST, error_model="numpy")
def lambert_lsq(L, m, sel, n, b):
    """Least squares m = L^T b over the selected samples (L (3, >= n)); False when fewer than 3 or degenerate."""
    a00 = a01 = a02 = a11 = a12 = a22 = y0 = y1 = y2 = 0.0
    cnt = 0
    for i in range(n):
        # (weights 0 / 1 rather than a branch: the loop vectorises; unselected m may be anything finite)
        s = 1.0 if sel[i] else 0.0
        lx, ly, lz = L[0, i] * s, L[1, i] * s, L[2, i] * s
        v = m[i] if sel[i] else 0.0
        a00 += lx * lx
        a01 += lx * ly
        a02 += lx * lz
        a11 += ly * ly
        a12 += ly * lz
        a22 += lz * lz
        y0 += v * lx
        y1 += v * ly
        y2 += v * lz
        cnt += 1 if sel[i] else 0
    if cnt < 3:
        return False
    return solve3(a00, a01, a02, a11, a12, a22, y0, y1, y2, b)
