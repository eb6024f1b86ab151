"""Relighting from the fitted maps (eq. 3), with the fit's visibility and ambient floor, parallel over rows."""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .layout import VIS_BITS, VIS_PER_BYTE, VIS_TOP
from .linalg import acos_deg
from .pixel_light import pinhole_point, pixel_geometry

# A specular colour below this fraction of the albedo (monochrome) is no colour at all (none was measured, or its
# chromaticity is noise): the lobe's excess or deficit takes the albedo's colour instead (docs/fitting.md, step 6).
SPECULAR_COLOUR_MIN = 0.1


@njit(cache=True, inline="always", fastmath=True)
def light_visibility(vis, r, c, vidx, vw, j):
    """Light j's visibility at pixel (r, c): its nearest fitted lamps' levels (vidx[j]), weighted vw[j]."""
    s = 0.0
    for i in range(vidx.shape[1]):
        k = vidx[j, i]
        lev = (vis[r, c, k // VIS_PER_BYTE] >> (VIS_BITS * (k % VIS_PER_BYTE))) & VIS_TOP
        s += vw[j, i] * lev
    return s / VIS_TOP


@njit(cache=True, inline="always", fastmath=True)
def excess_colour(a0, a1, a2, s0, s1, s2, wmono):
    """Eq. 3's S_rgb * A_m / S_m: the colour the lobe's excess (f - 1) is painted in, scaled so that in
    monochrome it is the albedo's — the albedo's own colour where no specular colour was measured
    (SPECULAR_COLOUR_MIN)."""
    am = wmono[0] * a0 + wmono[1] * a1 + wmono[2] * a2
    sm = wmono[0] * s0 + wmono[1] * s1 + wmono[2] * s2
    if not sm > SPECULAR_COLOUR_MIN * am:
        return a0, a1, a2
    k = am / sm if sm > 1e-9 else 0.0
    return s0 * k, s1 * k, s2 * k


@njit(parallel=True, cache=True, nogil=True, fastmath=True)
def relight_kernel(normal, albedo, spec_vec, spec_colour, lobe, G, pts, lights, gains, wmono, vis, vidx, vw, ambient,
                   out):
    """Eq. 3 for one or more lights: I = l.n * (A_rgb + (f(w) - 1) * S_rgb * A_m / S_m), summed over the lights
    (each light's contribution clamped at 0: a light adds light), each times its visibility at the pixel: the
    fitted lamps' visibility levels (vis, packed as fit_strip writes them, or an empty array: no shadows) of
    lamps vidx (J, n), weighted vw (J, n) (relight.visibility_weights). Each light's contribution is at least
    the ambient level (H, W, 3) the fit measured, scaled by the light's gain and falloff (ambient (0, 0, 3): no
    floor): a surface the light does not reach still shows the light the room and the object send back.

    normal, albedo, spec_vec (the lobe's axis), spec_colour: (H, W, 3); lobe: (H, W, 4) = pa, ps, fa, fs; lights
    (J, 3) positions (near: G[0] = 1 through the pinhole, 2 at the surface points pts (H, W, 3), the camera
    model's rays, as in fit_strip) or unit directions; gains (J, 3) colour and intensity of each light;
    out (H, W, 3)."""
    H, W = normal.shape[0], normal.shape[1]
    J = lights.shape[0]
    near = G[0] > 0.5
    shadows = vis.shape[0] > 0
    floor = ambient.shape[0] > 0
    light_rows = np.ascontiguousarray(lights.T)   # (3, J): pixel_geometry's layout
    for r in prange(H):
        L = np.empty((3, J))
        fall = np.ones(J)
        v = np.empty(3)
        if not near:
            for j in range(J):
                L[0, j], L[1, j], L[2, j] = lights[j, 0], lights[j, 1], lights[j, 2]
        for c in range(W):
            if near:
                if G[0] > 1.5:
                    px, py, pz = pts[r, c, 0], pts[r, c, 1], pts[r, c, 2]
                else:
                    px, py, pz = pinhole_point(r, c, G)
                pixel_geometry(px, py, pz, G, light_rows, J, L, fall, v)
            nx, ny, nz = normal[r, c, 0], normal[r, c, 1], normal[r, c, 2]
            a0, a1, a2 = albedo[r, c, 0], albedo[r, c, 1], albedo[r, c, 2]
            s0, s1, s2 = spec_colour[r, c, 0], spec_colour[r, c, 1], spec_colour[r, c, 2]
            s0, s1, s2 = excess_colour(a0, a1, a2, s0, s1, s2, wmono)
            pa, ps, fa, fs = lobe[r, c, 0], lobe[r, c, 1], lobe[r, c, 2], lobe[r, c, 3]
            has_lobe = ps > 0.0 and math.isfinite(pa) and math.isfinite(ps)
            ax, ay, az = spec_vec[r, c, 0], spec_vec[r, c, 1], spec_vec[r, c, 2]
            m0 = m1 = m2 = 0.0
            if floor:
                m0, m1, m2 = ambient[r, c, 0], ambient[r, c, 1], ambient[r, c, 2]
            o0 = o1 = o2 = 0.0
            for j in range(J):
                d0 = d1 = d2 = 0.0
                if floor:       # (this light's ambient level: the fit's, at the light's gain and falloff)
                    d0, d1, d2 = m0 * gains[j, 0] / fall[j], m1 * gains[j, 1] / fall[j], m2 * gains[j, 2] / fall[j]
                ln = L[0, j] * nx + L[1, j] * ny + L[2, j] * nz
                if ln <= 0.0:
                    o0, o1, o2 = o0 + d0, o1 + d1, o2 + d2
                    continue
                e = ln / fall[j]
                if shadows:
                    e *= light_visibility(vis, r, c, vidx, vw, j)
                f1 = 0.0
                if has_lobe:
                    w = acos_deg(L[0, j] * ax + L[1, j] * ay + L[2, j] * az)
                    t = w / ps
                    f1 = pa / (1.0 + t * t) + fa * w + fs - 1.0
                o0 += max(e * gains[j, 0] * max(a0 + f1 * s0, 0.0), d0)
                o1 += max(e * gains[j, 1] * max(a1 + f1 * s1, 0.0), d1)
                o2 += max(e * gains[j, 2] * max(a2 + f1 * s2, 0.0), d2)
            out[r, c, 0] = o0
            out[r, c, 1] = o1
            out[r, c, 2] = o2
