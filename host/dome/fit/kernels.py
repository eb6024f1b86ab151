"""Compiled per-pixel kernels of the photometric fit (numba, parallel over rows): light geometry, sample
selection, normals and albedo, specular quotient, specular vector and colour, the lobe fit.

Everything here works on one strip of the stack at a time:

    pix   (K, R, W, 3) float32  linear RGB of K images for R rows (the strip plus a one-row halo when pooling),
          or uint16             the images' own values, linear once multiplied by pscale (K,) (strips.StripReader)
    out   (Rout * W * NCH,) float32 the maps for the strip's output rows, one block per channel group of CH below:
                                 group [lo, hi) is out[Rout*W*lo : Rout*W*hi] as (Rout, W, hi - lo) (group_views),
                                 so each map is written to its file without a copy
    hist  (Rout, B) int64        per-row counts of the quotient histogram (log-spaced bins from 0.1 to 1000; pixels
                                 in every HIST_STRIDE-th row and column)

Geometry vector G (see geometry.py): mode (0 far light, 1 near light through the pinhole, 2 near light at given
surface points), fx, fy, cx, cy, camera position (3), plane z, reference distance.
Lamps (K, 3): positions in mm (near light) or unit directions (far light). gain (K, 3): per-lamp, per-channel
intensity factors divided out of every sample.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .params import P

# Output channels of `out`.
CH = {"normal": (0, 3), "albedo": (3, 6), "used": (6, 7), "normal_ls": (7, 10), "albedo_ls": (10, 11),
      "residual": (11, 12), "quotient_max": (12, 13), "specular_normal": (13, 16), "specular_angle": (16, 17),
      "specular_colour": (17, 20), "pa": (20, 21), "ps": (21, 22), "fa": (22, 23), "fs": (23, 24),
      "lobe_rms": (24, 25), "valid": (25, 26), "specular_vector": (26, 29), "lobe_axis": (29, 32),
      "ambient": (32, 35)}
NCH = 35
# Per channel: the first channel of its group, and the group's width (for the kernel's group-planar stores).
_CH_LO = np.array([lo for j in range(NCH) for lo, hi in CH.values() if lo <= j < hi], dtype=np.int64)
_CH_N = np.array([hi - lo for j in range(NCH) for lo, hi in CH.values() if lo <= j < hi], dtype=np.int64)
HIST_LO, HIST_HI = -1.0, 3.0          # log10 of the quotient histogram's range
RANK_BY_COUNTING = 160                # up to this many samples, ranks are counted (O(n^2) but vectorised)
HIST_STRIDE = 4                       # the histogram counts the pixels in every 4th row and column
# Relighting: a specular colour below this fraction of the albedo (monochrome) is no colour at all — none was
# measured (no unclipped lamp inside the cone, or none brighter than the diffuse part), or its chromaticity is
# noise — and the lobe's excess or deficit takes the albedo's colour instead. Before, such a pixel lost its lobe
# altogether (the excess was scaled by A_m / S_m with S = 0), and the paper beside the real coin relit as
# coloured speckle: held-out PSNR item9 21.6 -> 23.8 dB, item12 23.4 -> 24.9, the synthetic reliefs 22.9 -> 31.7
# (GGX) and 26.7 -> 33.1 (Lorentzian); 0.05 and 0.15 give the same within 0.1 dB.
SPECULAR_COLOUR_MIN = 0.1
VIS_BITS = 2                          # visibility: bits per lamp (levels 0..3 = 0, 1/3, 2/3, 1 of the model's light)
VIS_PER_BYTE = 8 // VIS_BITS
VIS_TOP = (1 << VIS_BITS) - 1

_DEG = 180.0 / math.pi
# Fast-math without the no-NaN / no-infinity assumptions: the kernels test for both (masked, unlit, clipped).
# With error_model="numpy" a division by zero gives inf / NaN instead of a checked exception: the checks kept
# the compiler from vectorising the sample loops, and every division here is guarded or its result tested.
_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}
# Indices into the parameter vector (compile-time constants for numba).
I_BAND_HI = P["band_hi"]
I_BAND_LO = P["band_lo"]
I_CONE_DEG = P["cone_deg"]
I_CONVERGE_DEG = P["converge_deg"]
I_DARK_LEVEL = P["dark_level"]
I_EXCLUDE_CONE_DEG = P["exclude_cone_deg"]
I_HISTOGRAM_BINS = P["histogram_bins"]
I_INIT_RANK_HI = P["init_rank_hi"]
I_INIT_RANK_LO = P["init_rank_lo"]
I_ITERATIONS = P["iterations"]
I_LOBE_AXIS = P["lobe_axis"]
I_LOBE_MIN_Q = P["lobe_min_q"]
I_LOBE_REFINE = P["lobe_refine"]
I_JOINT_GAIN = P["joint_gain"]
I_LM_ITERATIONS = P["lm_iterations"]
I_LM_DAMPING = P["lm_damping"]
I_GLOSS_GATE = P["gloss_gate"]
I_MIN_COS = P["min_cos"]
I_MIN_SAMPLES = P["min_samples"]
I_POOL = P["pool"]
I_PS_MAX = P["ps_max"]
I_PS_MIN = P["ps_min"]
I_Q_HI = P["q_hi"]
I_Q_LO = P["q_lo"]
I_SELECTION = P["selection"]


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _solve3(a00, a01, a02, a11, a12, a22, y0, y1, y2, out):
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


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _acos_deg(x):
    """arccos in degrees, |error| < 2e-6 deg (Abramowitz & Stegun 4.4.46; several times cheaper than libm's)."""
    x = min(1.0, max(-1.0, x))
    a = abs(x)
    p = (((((((-0.0012624911 * a + 0.0066700901) * a - 0.0170881256) * a + 0.0308918810) * a - 0.0501743046) * a
           + 0.0889789874) * a - 0.2145988016) * a + 1.5707963050)
    r = math.sqrt(1.0 - a) * p
    return (r if x >= 0.0 else math.pi - r) * _DEG


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _ls(L, m, sel, n, b):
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
    return _solve3(a00, a01, a02, a11, a12, a22, y0, y1, y2, b)


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _select_cumulative(m, valid, n, lo, hi, sel, minsamp):
    """The paper's band: sort, normalised cumulative sum, keep the samples whose cumulative value is in [lo, hi]."""
    key = np.empty(n)
    total = 0.0
    for i in range(n):
        key[i] = m[i] if valid[i] else np.inf
        sel[i] = False
        if valid[i]:
            total += max(m[i], 0.0)
    order = np.argsort(key)
    if total <= 0.0:
        return 0
    c = 0.0
    cnt = 0
    first = -1
    nvalid = 0
    for r in range(n):
        i = order[r]
        if not valid[i]:
            break
        nvalid += 1
        c += max(m[i], 0.0) / total
        if c >= lo and first < 0:
            first = r
        if lo <= c <= hi:
            sel[i] = True
            cnt += 1
    if cnt < minsamp and nvalid >= 3:
        # Too few in the band (a few bright samples hold most of the sum): take the ranks from where it starts.
        start = min(max(first, 0), nvalid - min(minsamp, nvalid))
        for r in range(start, start + min(minsamp, nvalid)):
            if not sel[order[r]]:
                sel[order[r]] = True
                cnt += 1
    return cnt


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _rank_counts(a, n, x):
    """(#(a[j] <= x), #(a[j] < x)) over a[:n]: x's rank range, by counting without branches (the loop vectorises;
    for 64 samples it is cheaper than any selection)."""
    n_le = 0
    n_lt = 0
    for j in range(n):
        n_le += 1 if a[j] <= x else 0
        n_lt += 1 if a[j] < x else 0
    return n_le, n_lt


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _count_below(a, n, x):
    """#(a[j] < x) over a[:n], without branches (the loop vectorises)."""
    n_lt = 0
    for j in range(n):
        n_lt += 1 if a[j] < x else 0
    return n_lt


_BITS_INF = 0x7FF0000000000000          # +inf as an int64 bit pattern


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _split(a, n, x):
    """(#(a[j] < x), min of a[j] >= x, max of a[j] < x) over a[:n] (int64; -1 and _BITS_INF when there is none), in
    one pass without branches (integer min and max vectorise; the float ones, with NaN to honour, did not)."""
    n_lt = 0
    above, below = np.int64(_BITS_INF), np.int64(-1)
    for j in range(n):
        lt = a[j] < x
        n_lt += 1 if lt else 0
        above = min(above, np.int64(_BITS_INF) if lt else a[j])
        below = max(below, a[j] if lt else np.int64(-1))
    return n_lt, above, below


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _order_statistic(a, n, r, x):
    """The r-th smallest (from 0, ties counted) of a[:n] (r < n), by walking from the guess x one distinct value
    at a time: exact whatever the guess, and a few passes when it is near (a neighbouring pixel's value).
    a and x are the bit patterns (int64) of non-negative floats or +inf, which order as the floats do. The r-th
    smallest is the value v with #(a < v) <= r < #(a <= v)."""
    n_lt, above, below = _split(a, n, x)
    if n_lt == r:
        return above
    if n_lt == r + 1:
        return below
    if n_lt < r:
        # Up: `above` (the least value >= x) has n_lt below it; it is the one if more than r are <= it.
        while True:
            n_le, nxt, _ = _split(a, n, above + 1)
            if n_le > r:
                return above
            above = nxt
    # Down: `below` (the greatest value < x) has more than r at or below it; it is the one if at most r are < it.
    while True:
        n_lt, _, nxt = _split(a, n, below)
        if n_lt <= r:
            return below
        below = nxt


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _kth_smallest(a, n, k, tmp):
    """The k-th smallest (0-based) of a[:n], by quickselect in the scratch tmp (a is left as it is): O(n), and no
    allocation (np.partition copies its input, which cost more than the selection on 64 samples)."""
    for i in range(n):
        tmp[i] = a[i]
    lo, hi = 0, n - 1
    while lo < hi:
        mid = (lo + hi) // 2
        # median of three as the pivot
        x, y, z = tmp[lo], tmp[mid], tmp[hi]
        pivot = max(min(x, y), min(max(x, y), z))
        i, j = lo, hi
        while i <= j:
            while tmp[i] < pivot:
                i += 1
            while tmp[j] > pivot:
                j -= 1
            if i <= j:
                tmp[i], tmp[j] = tmp[j], tmp[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return tmp[k]


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _adaptive(L, m, valid, n, K, v, prm, sel, newsel, prev, b, aw, bt, band):
    """Adaptive bounded regression, stage 1: start from a rank band of the lit samples, then iterate on the current
    normal's predictions. Returns the number of samples used (0: no fit). The n samples are blocks of K (one per
    lamp; several blocks when pooling a neighbourhood). Scratch: prev (n,) bool, aw (3, >= n), bt (3,).
    band (2,): the rank band's bounds at the previous pixel of the row (NaN: none), where the search for this
    pixel's starts; <- this pixel's."""
    dark = prm[I_DARK_LEVEL]
    key, dev, tmp = aw[0], aw[1], aw[2]
    nl = 0
    for i in range(n):
        lit = valid[i] & (m[i] > dark)
        key[i] = m[i] if lit else np.inf
        if lit:
            nl += 1
        sel[i] = False
    if nl < 3:
        return 0
    minsamp = int(prm[I_MIN_SAMPLES])
    lo = int(math.floor(prm[I_INIT_RANK_LO] * nl))
    hi = int(math.ceil(prm[I_INIT_RANK_HI] * nl))
    if hi - lo < minsamp:
        hi = min(nl, lo + minsamp)
        lo = max(0, hi - minsamp)
    # The rank band: samples whose value lies between the lo-th and the (hi-1)-th smallest, ties included.
    if n <= RANK_BY_COUNTING:
        if dark >= 0.0 and math.isfinite(band[0]) and math.isfinite(band[1]):
            # From the previous pixel's bounds: the neighbours' light differs little, so the walk to this pixel's
            # takes a few passes (the counting below takes n). The keys are positive (above the dark level) or
            # inf: their bit patterns order as they do.
            keyb, bandb = key.view(np.int64), band.view(np.int64)
            bandb[0] = _order_statistic(keyb, n, lo, bandb[0])
            bandb[1] = _order_statistic(keyb, n, hi - 1, bandb[1])
        else:
            # By counting: the r-th smallest (from 0, ties included) is the largest value with at most r smaller
            # ones (one comparison per pair; ranking each sample by #(<=) and #(<) took two).
            tlo, thi = -np.inf, -np.inf
            for i in range(n):
                n_lt = _count_below(key, n, key[i])
                tlo = max(tlo, key[i]) if n_lt <= lo else tlo
                thi = max(thi, key[i]) if n_lt <= hi - 1 else thi
            band[0], band[1] = tlo, thi
        tlo, thi = band[0], band[1]
    else:
        # Pooled (9 x 64 samples): the band's bounds are the lo-th and (hi-1)-th of the lamps' means over the
        # neighbourhood, ranked by counting. (Selecting the bounds among all the samples took two quickselects
        # whose branches the data defeats: about a third of the 3x3 fit's time, for a start the iterations
        # re-choose anyway.)
        nb = n // K
        nlk = 0
        for k in range(K):
            s = 0.0
            c = 0
            for j in range(nb):
                x = key[j * K + k]
                s += x if x != np.inf else 0.0
                c += 1 if x != np.inf else 0
            dev[k] = s / c if c > 0 else np.inf
            nlk += 1 if c > 0 else 0
        klo = int(math.floor(prm[I_INIT_RANK_LO] * nlk))
        khi = max(int(math.ceil(prm[I_INIT_RANK_HI] * nlk)), min(nlk, klo + 1))
        tlo, thi = np.inf, -np.inf
        for k in range(K):
            n_le, n_lt = _rank_counts(dev, K, dev[k])
            x = dev[k]
            tlo = x if n_lt <= klo < n_le else tlo
            thi = x if n_lt <= khi - 1 < n_le else thi
    for i in range(n):
        sel[i] = (key[i] != np.inf) & (key[i] >= tlo) & (key[i] <= thi)
    if not _ls(L, m, sel, n, b):
        for i in range(n):
            sel[i] = key[i] != np.inf
        if not _ls(L, m, sel, n, b):
            return 0
    min_cos = prm[I_MIN_COS]
    cos_cone = math.cos(prm[I_EXCLUDE_CONE_DEG] / _DEG)
    q_lo, q_hi = prm[I_Q_LO], prm[I_Q_HI]
    cos2_tol = math.cos(prm[I_CONVERGE_DEG] / _DEG) ** 2
    cnt = 0
    for it in range(int(prm[I_ITERATIONS])):
        rho = math.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
        if rho <= 0.0:
            return 0
        nx, ny, nz = b[0] / rho, b[1] / rho, b[2] / rho
        nv = nx * v[0] + ny * v[1] + nz * v[2]
        mx, my, mz = 2 * nv * nx - v[0], 2 * nv * ny - v[1], 2 * nv * nz - v[2]
        cnt = 0
        irho = 1.0 / rho
        for i in range(n):
            # eligible: lit, not in attached shadow, outside the specular cone (never a diffuse sample there);
            # written without branches so the loop vectorises
            c = L[0, i] * nx + L[1, i] * ny + L[2, i] * nz
            d = L[0, i] * mx + L[1, i] * my + L[2, i] * mz
            ok = (key[i] != np.inf) & (c >= min_cos) & (d <= cos_cone)
            q = m[i] * irho / max(c, 1e-12)
            dev[i] = q if ok else np.inf
            inb = ok & (q >= q_lo) & (q <= q_hi)
            newsel[i] = inb
            cnt += 1 if inb else 0
        if cnt < minsamp:
            # Too few consistent samples: the ones the current fit explains best, outside the cone (ranked by
            # max(q, 1/q), which orders as |log q| does).
            nfin = 0
            for i in range(n):
                if dev[i] != np.inf:
                    dev[i] = max(dev[i], 1.0 / max(dev[i], 1e-6))
                    nfin += 1
            cnt = 0
            for i in range(n):
                newsel[i] = False
            if nfin > 0:
                kk = min(minsamp, nfin) - 1
                if n <= RANK_BY_COUNTING:
                    # the kk-th smallest is the value with kk smaller ones, or ties reaching past it
                    t = np.inf
                    for i in range(n):
                        n_le, n_lt = _rank_counts(dev, n, dev[i])
                        if n_lt <= kk < n_le:
                            t = dev[i]
                else:
                    t = _kth_smallest(dev, n, kk, tmp)
                for i in range(n):
                    if dev[i] <= t and cnt < minsamp:
                        newsel[i] = True
                        cnt += 1
            if cnt < 3:
                break
        # (counted, not and-ed: short-circuit branches kept the loop from vectorising)
        nsame = 0
        ncycle = 0
        for i in range(n):
            nsame += 1 if newsel[i] == sel[i] else 0
            ncycle += 1 if newsel[i] == prev[i] else 0
        if nsame == n or (it > 0 and ncycle == n):
            break        # converged, or back to the selection before this one (a two-cycle: keep this one)
        for i in range(n):
            prev[i] = sel[i]
            sel[i] = newsel[i]
        if not _ls(L, m, sel, n, bt):
            break
        dot = b[0] * bt[0] + b[1] * bt[1] + b[2] * bt[2]
        nn = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]) * (bt[0] * bt[0] + bt[1] * bt[1] + bt[2] * bt[2])
        b[0], b[1], b[2] = bt[0], bt[1], bt[2]
        if dot > 0.0 and dot * dot >= cos2_tol * nn:
            break        # the normal has stopped moving: what still changes is the noise's samples at the band edges
    cnt = 0
    for i in range(n):
        cnt += 1 if sel[i] else 0
    return cnt


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _pinhole_point(r, c, G):
    """The surface point (mm, plane z = G[8]) seen by pixel (r, c) through the pinhole model of G, looking down."""
    fx, fy, cx, cy = G[1], G[2], G[3], G[4]
    ox, oy, oz, pz = G[5], G[6], G[7], G[8]
    t = oz - pz
    return ox + (c - cx) / fx * t, oy - (r - cy) / fy * t, pz


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _pixel_geometry(px, py, pz, G, lamps, K, L, fall, v):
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


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _fit_lobe(w, q, n, ps_min, ps_max, res, beta, mo):
    """Fit q = pa / (1 + (w/ps)^2) + fa*w + fs: for a fixed ps the model is linear in (pa, fa, fs), so search ps
    (log grid, then golden section) with a linear solve inside. res <- (pa, ps, fa, fs, rms); beta (3,), mo (6,):
    scratch. False if < 4 samples."""
    if n < 4:
        return False
    _lobe_moments(w, q, n, mo)
    best_sse, best_ps = np.inf, ps_min
    ngrid = 14
    step = math.exp(math.log(ps_max / ps_min) / (ngrid - 1))
    ps = ps_min
    for g in range(ngrid):
        sse = _lobe_sse(w, q, n, ps, mo, beta)
        if sse < best_sse:
            best_sse, best_ps = sse, ps
        ps *= step
    a, bb = max(ps_min, best_ps / step), min(ps_max, best_ps * step)
    gr = 0.6180339887498949
    x1 = bb - gr * (bb - a)
    x2 = a + gr * (bb - a)
    f1 = _lobe_sse(w, q, n, x1, mo, beta)
    f2 = _lobe_sse(w, q, n, x2, mo, beta)
    for _ in range(8):
        if f1 < f2:
            bb, x2, f2 = x2, x1, f1
            x1 = bb - gr * (bb - a)
            f1 = _lobe_sse(w, q, n, x1, mo, beta)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + gr * (bb - a)
            f2 = _lobe_sse(w, q, n, x2, mo, beta)
    ps = x1 if f1 < f2 else x2
    if min(f1, f2) > best_sse:
        ps = best_ps
    sse = _lobe_sse(w, q, n, ps, mo, beta)
    res[0], res[1], res[2], res[3] = beta[0], ps, beta[1], beta[2]
    res[4] = math.sqrt(max(sse, 0.0) / n)
    return True


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _solve_lobe(a00, a01, a02, a11, a12, a22, y0, y1, y2, coef):
    """Least squares for (peak, flank slope, flank offset) from the normal equations, the peak kept >= 0 (with
    no peak, or an inverted one, the flank line alone). False when even the line is undetermined."""
    if _solve3(a00, a01, a02, a11, a12, a22, y0, y1, y2, coef) and coef[0] >= 0.0:
        return True
    coef[0] = 0.0
    det = a11 * a22 - a12 * a12
    if not det > 1e-12 * a11 * a22:
        return False
    coef[1] = (a22 * y1 - a12 * y2) / det
    coef[2] = (a11 * y2 - a12 * y1) / det
    return True


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _lobe_moments(w, q, n, mo):
    """The sums of the lobe fit's normal equations that do not depend on ps, computed once per fit:
    mo <- (sum w^2, sum w, n, sum w q, sum q, sum q^2)."""
    a11 = a12 = y1 = y2 = qq = 0.0
    for i in range(n):
        a11 += w[i] * w[i]
        a12 += w[i]
        y1 += w[i] * q[i]
        y2 += q[i]
        qq += q[i] * q[i]
    mo[0], mo[1], mo[2], mo[3], mo[4], mo[5] = a11, a12, float(n), y1, y2, qq


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _lobe_sse(w, q, n, ps, mo, beta):
    """Linear least squares of (pa, fa, fs) for a fixed ps (pa kept >= 0); returns the sum of squared residuals
    (from the normal equations: one pass over the ps-dependent sums; mo from _lobe_moments)."""
    a00 = a01 = a02 = y0 = 0.0
    ips2 = 1.0 / (ps * ps)
    for i in range(n):
        g = 1.0 / (1.0 + w[i] * w[i] * ips2)
        a00 += g * g
        a01 += g * w[i]
        a02 += g
        y0 += g * q[i]
    return _lobe_solve_sse(a00, a01, a02, y0, mo, beta)


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _lobe_solve_sse(a00, a01, a02, y0, mo, beta):
    """Solve the lobe's linear coefficients from the ps-dependent sums and the moments mo; beta <- (pa, fa, fs);
    returns the sum of squared residuals."""
    a11, a12, a22, y1, y2, qq = mo[0], mo[1], mo[2], mo[3], mo[4], mo[5]
    if not _solve_lobe(a00, a01, a02, a11, a12, a22, y0, y1, y2, beta):
        beta[0], beta[1], beta[2] = 0.0, 0.0, y2 / a22
    b0, b1, b2 = beta[0], beta[1], beta[2]
    quad = b0 * b0 * a00 + b1 * b1 * a11 + b2 * b2 * a22 + 2 * (b0 * b1 * a01 + b0 * b2 * a02 + b1 * b2 * a12)
    return max(qq - 2 * (b0 * y0 + b1 * y1 + b2 * y2) + quad, 0.0)


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _compact(L, m, S, n, C):
    """The samples S of (L, m) packed into the rows of C (4, >= n): lx, ly, lz, m, so the joint fit's loops run
    over contiguous arrays without branches (the compiler vectorises them). Returns their number."""
    j = 0
    for i in range(n):
        # (written every time, kept by advancing j: no branch to mispredict on a random selection)
        C[0, j], C[1, j], C[2, j], C[3, j] = L[0, i], L[1, i], L[2, i], m[i]
        j += 1 if S[i] else 0
    return j


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _joint_eval(C, nc, nvec, v, ps, coef, keep):
    """The model m = (l.n) * (c0 g(w; ps) + c1 w/90 + c2), g = 1 / (1 + (w/ps)^2), w the angle (degrees) from
    the mirror direction of nvec: solve c by least squares over the nc packed samples C (c0 >= 0) and return the
    sum of squared residuals (from the normal equations: one pass).
    keep (5, >= nc): <- each sample's l.n (clipped at 0), w, cos w, g, and in keep[4, :6] the sums of the model's
    normal equations, which the Gauss-Newton step at this point takes rather than compute them again."""
    nx, ny, nz = nvec[0], nvec[1], nvec[2]
    nv = nx * v[0] + ny * v[1] + nz * v[2]
    mx, my, mz = 2 * nv * nx - v[0], 2 * nv * ny - v[1], 2 * nv * nz - v[2]
    a00 = a01 = a02 = a11 = a12 = a22 = y0 = y1 = y2 = mm = 0.0
    ips = 1.0 / ps
    for i in range(nc):
        lx, ly, lz, mi = C[0, i], C[1, i], C[2, i], C[3, i]
        c = max(lx * nx + ly * ny + lz * nz, 0.0)
        d = min(1.0, max(-1.0, lx * mx + ly * my + lz * mz))
        w = _acos_deg(d)
        t = w * ips
        gg = 1.0 / (1.0 + t * t)
        keep[0, i], keep[1, i], keep[2, i], keep[3, i] = c, w, d, gg
        x0 = c * gg
        x1 = c * w * (1.0 / 90.0)
        a00 += x0 * x0
        a01 += x0 * x1
        a02 += x0 * c
        a11 += x1 * x1
        a12 += x1 * c
        a22 += c * c
        y0 += x0 * mi
        y1 += x1 * mi
        y2 += c * mi
        mm += mi * mi
    keep[4, 0], keep[4, 1], keep[4, 2], keep[4, 3], keep[4, 4], keep[4, 5] = a00, a01, a02, a11, a12, a22
    if not _solve_lobe(a00, a01, a02, a11, a12, a22, y0, y1, y2, coef):
        coef[0], coef[1], coef[2] = 0.0, 0.0, 0.0       # (defined, not what an earlier solve left)
        return np.inf
    c0, c1, c2 = coef[0], coef[1], coef[2]
    quad = (c0 * c0 * a00 + c1 * c1 * a11 + c2 * c2 * a22
            + 2 * (c0 * c1 * a01 + c0 * c2 * a02 + c1 * c2 * a12))
    return max(mm - 2 * (c0 * y0 + c1 * y1 + c2 * y2) + quad, 0.0)


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _joint_normal_equations(C, nc, nvec, v, ps, coef, A, g, z, keep):
    """Gauss-Newton normal equations for (tangent angles a, b of the normal; log ps) at fixed coefficients, over
    the nc packed samples C: A = D^T D, g = D^T r with D = d model / d theta (analytic), r the residuals.
    keep: what _joint_eval kept at this point (nvec, ps; its coefficients are coef). z: scratch (3,)."""
    nx, ny, nz = nvec[0], nvec[1], nvec[2]
    if abs(nz) < 0.9:
        tx, ty, tz = -ny, nx, 0.0
    else:
        tx, ty, tz = 0.0, -nz, ny
    tn = math.sqrt(tx * tx + ty * ty + tz * tz)
    tx, ty, tz = tx / tn, ty / tn, tz / tn
    ux, uy, uz = ny * tz - nz * ty, nz * tx - nx * tz, nx * ty - ny * tx
    nv = nx * v[0] + ny * v[1] + nz * v[2]
    tv, uv = tx * v[0] + ty * v[1] + tz * v[2], ux * v[0] + uy * v[1] + uz * v[2]
    # d mirror / d a = 2 (t.v) n + 2 (n.v) t, likewise for u
    dmax, dmay, dmaz = 2 * tv * nx + 2 * nv * tx, 2 * tv * ny + 2 * nv * ty, 2 * tv * nz + 2 * nv * tz
    dmbx, dmby, dmbz = 2 * uv * nx + 2 * nv * ux, 2 * uv * ny + 2 * nv * uy, 2 * uv * nz + 2 * nv * uz
    c0, c1, c2 = coef[0], coef[1], coef[2]
    ips = 1.0 / ps
    b00 = b01 = b02 = b10 = b11 = b12 = b20 = b21 = b22 = 0.0
    a00 = a01 = a02 = a11 = a12 = a22 = g0 = g1 = g2 = 0.0
    for i in range(nc):
        lx, ly, lz, mi = C[0, i], C[1, i], C[2, i], C[3, i]
        c, w, d, gg = keep[0, i], keep[1, i], keep[2, i], keep[3, i]
        t = w * ips
        shape = c0 * gg + c1 * w * (1.0 / 90.0) + c2
        r = mi - c * shape
        dw_dd = -_DEG / max(math.sqrt(1.0 - d * d), 1e-3)
        dmodel_dw = c * (c0 * (-2.0 * t * ips) * gg * gg + c1 * (1.0 / 90.0))
        da = (lx * tx + ly * ty + lz * tz) * shape + dmodel_dw * dw_dd * (lx * dmax + ly * dmay + lz * dmaz)
        db = (lx * ux + ly * uy + lz * uz) * shape + dmodel_dw * dw_dd * (lx * dmbx + ly * dmby + lz * dmbz)
        du = c * c0 * 2.0 * t * t * gg * gg
        x0, x1 = c * gg, c * w * (1.0 / 90.0)
        b00 += x0 * da
        b01 += x0 * db
        b02 += x0 * du
        b10 += x1 * da
        b11 += x1 * db
        b12 += x1 * du
        b20 += c * da
        b21 += c * db
        b22 += c * du
        a00 += da * da
        a01 += da * db
        a02 += da * du
        a11 += db * db
        a12 += db * du
        a22 += du * du
        g0 += da * r
        g1 += db * r
        g2 += du * r
    A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2] = a00, a01, a02, a11, a12, a22
    g[0], g[1], g[2] = g0, g1, g2
    # Variable projection (Kaufman): the coefficients follow theta, so only the part of D that the model's own
    # columns X cannot absorb counts: A <- D^T D - (X^T D)^T (X^T X)^-1 (X^T D).
    m00, m01, m02, m11, m12, m22 = keep[4, 0], keep[4, 1], keep[4, 2], keep[4, 3], keep[4, 4], keep[4, 5]
    if _solve3(m00, m01, m02, m11, m12, m22, b00, b10, b20, z):
        A[0, 0] -= b00 * z[0] + b10 * z[1] + b20 * z[2]
        A[0, 1] -= b01 * z[0] + b11 * z[1] + b21 * z[2]
        A[0, 2] -= b02 * z[0] + b12 * z[1] + b22 * z[2]
    if _solve3(m00, m01, m02, m11, m12, m22, b01, b11, b21, z):
        A[1, 1] -= b01 * z[0] + b11 * z[1] + b21 * z[2]
        A[1, 2] -= b02 * z[0] + b12 * z[1] + b22 * z[2]
    if _solve3(m00, m01, m02, m11, m12, m22, b02, b12, b22, z):
        A[2, 2] -= b02 * z[0] + b12 * z[1] + b22 * z[2]


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _tangent_normal(n0, a, b, out):
    """n0 moved by (a, b) radians along two tangent directions, normalised."""
    if abs(n0[2]) < 0.9:
        tx, ty, tz = -n0[1], n0[0], 0.0
    else:
        tx, ty, tz = 0.0, -n0[2], n0[1]
    tn = math.sqrt(tx * tx + ty * ty + tz * tz)
    tx, ty, tz = tx / tn, ty / tn, tz / tn
    ux, uy, uz = n0[1] * tz - n0[2] * ty, n0[2] * tx - n0[0] * tz, n0[0] * ty - n0[1] * tx
    x, y, z = n0[0] + a * tx + b * ux, n0[1] + a * ty + b * uy, n0[2] + a * tz + b * uz
    nn = math.sqrt(x * x + y * y + z * z)
    out[0], out[1], out[2] = x / nn, y / nn, z / nn


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _lambert_sse(L, m, S, n, b):
    """Sum of squared residuals of the best Lambertian fit m = l.b over samples S (b: scratch (3,))."""
    if not _ls(L, m, S, n, b):
        return np.inf
    sse = 0.0
    for i in range(n):
        if S[i]:
            e = m[i] - (L[0, i] * b[0] + L[1, i] * b[1] + L[2, i] * b[2])
            sse += e * e
    return sse


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _joint_fit(L, m, valid, n, v, nvec, prm, passes, S, jc, wk, warm):
    """Levenberg-Marquardt over (normal: two tangent angles, log ps) with the lobe's linear coefficients solved
    at every trial (variable projection; the Gauss-Newton step from the analytic Jacobian at fixed coefficients).
    nvec: the start on entry, the fitted normal on success; jc <- (c0, c1, c2, ps). Samples: valid, l.n >= min_cos,
    and not in cast shadow (measured below q_lo times the model), re-chosen on each pass.
    warm (5,): (normal, ps, 1) proposed from the joint fits of the pixels to the left, or warm[4] = 0 for none:
    the start where it fits this pixel's samples better than nvec does at the same ps (neighbours' normals differ
    little on most of a surface, and from there the fit converges in fewer steps, without the search for a ps).
    wk: scratch (27, >= max(n, 6)) float64, allocated once per row (allocating per pixel cost as much as the arithmetic)."""
    min_cos, q_lo = prm[I_MIN_COS], prm[I_Q_LO]
    ps_min, ps_max = prm[I_PS_MIN], prm[I_PS_MAX]
    C = wk[0:4]
    ws = wk[4]
    qs = wk[5]
    coef, ctrial, step, g, trial, cur, z = wk[6], wk[7], wk[8], wk[9], wk[10], wk[11], wk[12]
    A = wk[13:16, 0:3]
    mo = wk[16, 0:6]
    # What the evaluation at the current point kept for its Gauss-Newton step, and what a trial's keeps (swapped
    # when the trial is taken).
    kc, kt = wk[17:22], wk[22:27]
    cur[0], cur[1], cur[2] = nvec[0], nvec[1], nvec[2]
    nq = 0
    for i in range(n):
        S[i] = valid[i] & (L[0, i] * cur[0] + L[1, i] * cur[1] + L[2, i] * cur[2] >= min_cos)
        nq += 1 if S[i] else 0
    if nq < 8:
        return False
    ps = 10.0          # (kept if every trial fails)
    warm_started = False
    # The sum of squares of the evaluation kc holds: at cur, ps, coef over the samples C packs (those of S), or
    # inf for none. An evaluation is not repeated while none of these has changed (a sample choice that comes out
    # as it was is the common case; 3-4 % of the kernels' time on the bench stack).
    kept = np.inf
    if warm[4] > 0.5:
        # The neighbour's solution, if it explains these samples better than the start does at the same ps.
        nc = _compact(L, m, S, n, C)
        trial[0], trial[1], trial[2] = warm[0], warm[1], warm[2]
        # (a start whose model cannot be solved at all is no start)
        s_warm = _joint_eval(C, nc, trial, v, warm[3], ctrial, kc)
        if s_warm < np.inf and s_warm <= _joint_eval(C, nc, cur, v, warm[3], coef, kt):
            cur[0], cur[1], cur[2] = warm[0], warm[1], warm[2]
            ps = warm[3]
            coef[0], coef[1], coef[2] = ctrial[0], ctrial[1], ctrial[2]
            kept = s_warm
            warm_started = True
    if not warm_started:
        # Start ps from a coarse search at the start normal (the lobe fit to its quotients: angles computed once).
        nv = cur[0] * v[0] + cur[1] * v[1] + cur[2] * v[2]
        mx, my, mz = 2 * nv * cur[0] - v[0], 2 * nv * cur[1] - v[1], 2 * nv * cur[2] - v[2]
        # Angles and quotients of every sample first (this loop vectorises), then the chosen ones packed: packing
        # in the same loop made the arccos scalar, and that loop cost as much as two Levenberg-Marquardt steps.
        wall, qall = C[0], C[1]          # (C is free until the first pass packs into it)
        for i in range(n):
            wall[i] = _acos_deg(L[0, i] * mx + L[1, i] * my + L[2, i] * mz)
            qall[i] = m[i] / max(L[0, i] * cur[0] + L[1, i] * cur[1] + L[2, i] * cur[2], 1e-12)
        nq = 0
        for i in range(n):
            # (packed by advancing nq, without a branch; nq <= i, so the writes stay in bounds)
            ws[nq] = wall[i]
            qs[nq] = qall[i]
            nq += 1 if S[i] else 0
        best = np.inf
        _lobe_moments(ws, qs, nq, mo)
        ratio = math.exp(math.log(ps_max / ps_min) / 7)
        p = ps_min
        for k in range(8):
            sse = _lobe_sse(ws, qs, nq, p, mo, coef)
            if sse < best:
                best, ps = sse, p
            p *= ratio
    sse = np.inf
    for p_i in range(passes):
        # Samples: the lit, valid ones, minus those far below the current model (cast shadow). (A warm start's
        # coefficients, and a later pass's, are those of the current samples already.)
        if not kept < np.inf:
            nc = _compact(L, m, S, n, C)
            kept = _joint_eval(C, nc, cur, v, ps, coef, kc)
        nv = cur[0] * v[0] + cur[1] * v[1] + cur[2] * v[2]
        mx, my, mz = 2 * nv * cur[0] - v[0], 2 * nv * cur[1] - v[1], 2 * nv * cur[2] - v[2]
        cnt = 0
        changed = 0
        for i in range(n):
            c = L[0, i] * cur[0] + L[1, i] * cur[1] + L[2, i] * cur[2]
            d = L[0, i] * mx + L[1, i] * my + L[2, i] * mz
            w = _acos_deg(d)
            pred = c * (coef[0] / (1.0 + (w / ps) ** 2) + coef[1] * w / 90.0 + coef[2])
            chosen = valid[i] & (c >= min_cos) & ~((pred > 0) & (m[i] < q_lo * pred))
            changed += 1 if chosen != S[i] else 0
            S[i] = chosen
            cnt += 1 if chosen else 0
        if cnt < 8:
            return False
        lam = prm[I_LM_DAMPING]
        if changed > 0 or not kept < np.inf:
            nc = _compact(L, m, S, n, C)
            sse = _joint_eval(C, nc, cur, v, ps, coef, kc)
        else:
            sse = kept
        if not sse < np.inf:
            return False         # (the model's coefficients are undetermined on these samples: no joint fit)
        for it in range(int(prm[I_LM_ITERATIONS])):
            _joint_normal_equations(C, nc, cur, v, ps, coef, A, g, z, kc)
            improved = False
            da = db = du = gain = 0.0
            for _t in range(6):
                if not _solve3(A[0, 0] * (1 + lam), A[0, 1], A[0, 2], A[1, 1] * (1 + lam), A[1, 2],
                               A[2, 2] * (1 + lam) + 1e-12, g[0], g[1], g[2], step):
                    lam *= 10.0
                    continue
                da, db = max(-0.2, min(0.2, step[0])), max(-0.2, min(0.2, step[1]))
                du = max(-1.0, min(1.0, step[2]))
                _tangent_normal(cur, da, db, trial)
                pt = min(ps_max, max(ps_min, ps * math.exp(du)))
                st = _joint_eval(C, nc, trial, v, pt, ctrial, kt)
                if st < sse:
                    kc, kt = kt, kc
                    cur[0], cur[1], cur[2] = trial[0], trial[1], trial[2]
                    coef[0], coef[1], coef[2] = ctrial[0], ctrial[1], ctrial[2]
                    ps = pt
                    gain = sse - st
                    sse = st
                    lam = max(lam / 3.0, 1e-7)
                    improved = True
                    break
                lam *= 4.0
            # Stop once a step gains less than a tenth of the noise variance (sse / (nc - 5): one unit of
            # chi-square is a one-sigma change of the parameters), or moves the normal less than 1e-4 rad.
            if not improved or gain < 0.1 * sse / max(nc - 5, 1) or (abs(da) + abs(db) < 1e-4 and abs(du) < 1e-2):
                break
        kept = sse           # (kc: the evaluation at the point the steps ended on, swapped in with each step taken)
    if cur[0] * v[0] + cur[1] * v[1] + cur[2] * v[2] <= 0.0:
        return False
    # Keep the joint fit only where the lobe explains much of what a Lambertian surface cannot (on a matte
    # surface its extra freedom would only fit the noise).
    slam = _lambert_sse(L, m, S, n, step)
    if not sse < prm[I_JOINT_GAIN] * slam:
        return False
    nvec[0], nvec[1], nvec[2] = cur[0], cur[1], cur[2]
    jc[0], jc[1], jc[2], jc[3] = coef[0], coef[1], coef[2], ps
    return True


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _albedo_lambert(Ls, Is, ms, sel, ns, nx, ny, nz, rho, cnt, o):
    """RGB albedo o[3:6] of I_c = A_c (l.n) over the selected samples, and the residual o[11] (in units of l.n).
    (Selected by value, not by branch: the loop vectorises; an unselected sample may be NaN.)"""
    saa = se = s0 = s1 = s2 = 0.0
    for i in range(ns):
        cs = Ls[0, i] * nx + Ls[1, i] * ny + Ls[2, i] * nz
        x = cs if sel[i] else 0.0
        saa += x * x
        s0 += Is[0, i] * x if sel[i] else 0.0
        s1 += Is[1, i] * x if sel[i] else 0.0
        s2 += Is[2, i] * x if sel[i] else 0.0
        e = ms[i] / rho - cs if sel[i] else 0.0
        se += e * e
    if saa > 0:
        o[3], o[4], o[5] = s0 / saa, s1 / saa, s2 / saa
    o[11] = math.sqrt(se / max(cnt, 1))


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _albedo_joint(Ls, Is, ms, sel, ns, nx, ny, nz, mx, my, mz, rho, jc, cnt, o):
    """With the joint model, per channel: I_c = (l.n) * (A_c * (1 + c1/c2 * w/90) + B_c * g(w)), so the specular
    part may have its own colour (gold): A_c -> o[3:6], and the residual o[11]. (mx, my, mz): the mirror direction
    of the normal (nx, ny, nz); jc: the joint fit's (c0, c1, c2, ps)."""
    saa = sab = sbb = se = 0.0
    s0 = s1 = s2 = t0 = t1 = t2 = 0.0
    fa, pk, ips = jc[1] / jc[2] / 90.0, jc[0] / jc[2], 1.0 / jc[3]
    for i in range(ns):
        cs = Ls[0, i] * nx + Ls[1, i] * ny + Ls[2, i] * nz
        w = _acos_deg(Ls[0, i] * mx + Ls[1, i] * my + Ls[2, i] * mz)
        t = w * ips
        xa = cs * (1.0 + fa * w) if sel[i] else 0.0
        xb = cs / (1.0 + t * t) if sel[i] else 0.0
        i0 = Is[0, i] if sel[i] else 0.0
        i1 = Is[1, i] if sel[i] else 0.0
        i2 = Is[2, i] if sel[i] else 0.0
        saa += xa * xa
        sab += xa * xb
        sbb += xb * xb
        s0 += i0 * xa
        s1 += i1 * xa
        s2 += i2 * xa
        t0 += i0 * xb
        t1 += i1 * xb
        t2 += i2 * xb
        e = ms[i] / rho - xa - pk * xb if sel[i] else 0.0
        se += e * e
    det2 = saa * sbb - sab * sab
    if det2 > 1e-9 * saa * sbb:
        o[3], o[4], o[5] = (sbb * s0 - sab * t0) / det2, (sbb * s1 - sab * t1) / det2, (sbb * s2 - sab * t2) / det2
    elif saa > 0:
        o[3], o[4], o[5] = s0 / saa, s1 / saa, s2 / saa
    o[11] = math.sqrt(se / max(cnt, 1))


@njit(parallel=True, cache=True, nogil=True, fastmath=_FAST, error_model="numpy")
def fit_strip(pix, pscale, psat, row0, first, nout, G, pts, lamps, gain, wmono, prm, mask, out, hist, qout, vis):
    """Steps 1-5 for rows [first, first + nout) of `pix` (image rows row0 + first ...; linear values
    pix * pscale[k]), pixels where mask (nout, W) is nonzero. See the module docstring. psat (K,): a sample of image
    k is clipped from this linear value (the saturation level as stored, times the exposure scaling: clipping
    happens in the camera). pts: (nout, W, 3) surface points (mm) of the output pixels when G[0] = 2
    (the camera model's rays), else an empty array. qout: (nout, W, K) per-lamp quotients (NaN where undefined), or
    an empty array when they are not wanted. vis: (nout, W, ceil(K / VIS_PER_BYTE)) uint8, each lamp's visibility
    (see visibility_levels), or an empty array."""
    want_q = qout.shape[0] > 0
    want_v = vis.shape[0] > 0
    K, R, W = pix.shape[0], pix.shape[1], pix.shape[2]
    pool = int(prm[I_POOL])
    mode = int(prm[I_SELECTION])
    nb = int(prm[I_HISTOGRAM_BINS])
    cos_spec = math.cos(prm[I_CONE_DEG] / _DEG)
    min_cos = prm[I_MIN_COS]
    lobe_min_q = prm[I_LOBE_MIN_Q]
    axis_mirror = prm[I_LOBE_AXIS] > 0.5
    minsamp = int(prm[I_MIN_SAMPLES])
    refine = int(prm[I_LOBE_REFINE])
    lamp_rows = np.ascontiguousarray(lamps.T)     # (3, K): _pixel_geometry's layout
    for ro in prange(nout):
        r = first + ro
        rimg = row0 + r
        NS = K * pool * pool
        L = np.empty((3, K))
        fall = np.empty(K)
        scale = np.empty((K, 3))
        v = np.empty(3)
        Ls = np.empty((3, NS))
        ms = np.empty(NS)
        Is = np.empty((3, NS))
        vs = np.empty(NS, dtype=np.bool_)
        fin = np.empty(NS, dtype=np.bool_)
        sel = np.empty(NS, dtype=np.bool_)
        newsel = np.empty(NS, dtype=np.bool_)
        prev = np.empty(NS, dtype=np.bool_)
        igain = np.empty((K, 3))
        for k in range(K):
            for ch in range(3):
                igain[k, ch] = 1.0 / gain[k, ch]
        jc = np.zeros(4)
        b = np.empty(3)
        n0 = np.empty(3)
        js = np.empty(NS, dtype=np.bool_)
        q = np.empty(K)
        wq = np.empty(K)
        lw = np.empty(K)
        lq = np.empty(K)
        res = np.empty(5)
        wk = np.empty((27, max(K, 6)))
        warm = np.zeros(5)
        band = np.full(2, np.nan)
        prev1 = np.zeros(4)
        prev2 = np.zeros(4)
        col1 = col2 = -3
        mo = np.empty(6)
        aw = np.empty((3, NS))
        bt = np.empty(3)
        hrow = np.zeros(nb, dtype=np.int64)
        hist_row = rimg % HIST_STRIDE == 0
        orow = np.empty((W, NCH), dtype=np.float32)     # the row's maps, pixel-interleaved (scattered at the end)
        for c in range(W):
            o = orow[c]
            for j in range(NCH):
                o[j] = 0.0
            if want_v:          # (a pixel not fitted is not shadowed: the model's own light stands)
                for j in range(vis.shape[2]):
                    vis[ro, c, j] = 255
            if mask[ro, c] == 0:
                continue
            if G[0] > 1.5:      # the camera model's own rays (distortion, rotation): points given per pixel
                px, py, pz = pts[ro, c, 0], pts[ro, c, 1], pts[ro, c, 2]
            else:
                px, py, pz = _pinhole_point(rimg, c, G)
            _pixel_geometry(px, py, pz, G, lamp_rows, K, L, fall, v)
            for k in range(K):
                for ch in range(3):
                    scale[k, ch] = fall[k] * igain[k, ch]
            # Gather the samples (the centre pixel first, then its neighbours when pooling).
            ns = 0
            for nb_i in range(pool * pool):
                # The centre first (its K samples are the first K), then the neighbours.
                dr, dc = 0, 0
                if nb_i > 0:
                    j = nb_i - 1 if nb_i - 1 < 4 else nb_i
                    dr, dc = j // 3 - 1, j % 3 - 1
                rr = min(max(r + dr, 0), R - 1)
                cc = min(max(c + dc, 0), W - 1)
                for k in range(K):
                    ok = True
                    unsat = True
                    mono = 0.0
                    for ch in range(3):
                        raw = pix[k, rr, cc, ch] * pscale[k]
                        val = raw * scale[k, ch]
                        if not math.isfinite(val):
                            ok = False
                        if raw >= psat[k]:
                            unsat = False
                        Is[ch, ns] = val
                        mono += wmono[ch] * val
                    Ls[0, ns], Ls[1, ns], Ls[2, ns] = L[0, k], L[1, k], L[2, k]
                    ms[ns] = mono if ok else 0.0
                    fin[ns] = ok
                    vs[ns] = ok & unsat
                    ns += 1
            # Baseline: plain least squares over every sample (shadows and highlights included).
            for i in range(K):
                sel[i] = fin[i]
            if _ls(Ls, ms, sel, K, b):
                rl = math.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
                if rl > 0:
                    o[7], o[8], o[9], o[10] = b[0] / rl, b[1] / rl, b[2] / rl, rl
            # Step 1: the selected regression.
            if mode == 0:
                cnt = _adaptive(Ls, ms, vs, ns, K, v, prm, sel, newsel, prev, b, aw, bt, band)
                ok = cnt >= 3
            elif mode == 1:
                # (the paper's band: over every sample, clipped ones included — they sit above the band)
                cnt = _select_cumulative(ms, fin, ns, prm[I_BAND_LO], prm[I_BAND_HI], sel, minsamp)
                ok = cnt >= 3 and _ls(Ls, ms, sel, ns, b)
            else:
                cnt = 0
                for i in range(ns):
                    sel[i] = vs[i]
                    cnt += 1 if vs[i] else 0
                ok = _ls(Ls, ms, sel, ns, b)
            if not ok:
                continue
            joint = False
            # (a start from the pixel to the left only: the rows are fitted in parallel, each from left to right)
            warm[4] = 0.0
            if col1 == c - 1:
                warm[0], warm[1], warm[2], warm[3], warm[4] = prev1[0], prev1[1], prev1[2], prev1[3], 1.0
                if col2 == c - 2:
                    # extrapolated from the two to the left (a smooth surface's normal turns steadily)
                    ex, ey, ez = 2 * prev1[0] - prev2[0], 2 * prev1[1] - prev2[1], 2 * prev1[2] - prev2[2]
                    en = math.sqrt(ex * ex + ey * ey + ez * ez)
                    if en > 0.5:
                        warm[0], warm[1], warm[2] = ex / en, ey / en, ez / en
            if mode == 0 and refine > 0:
                # Adaptive, second stage: a glossy lobe reaches far (a Lorentzian's tail falls only as 1/w^2), so
                # no sample is purely diffuse and the bounded regression leans toward the mirror direction. Fit
                # normal and lobe together, I = (l.b) * f(w(n)), from that start (variable projection: the lobe's
                # linear coefficients are solved inside), on the lit, unclipped, unshadowed samples.
                rho = math.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
                glossy = False
                if rho > 0:
                    for k in range(K):
                        ck = (L[0, k] * b[0] + L[1, k] * b[1] + L[2, k] * b[2]) / rho
                        if vs[k] and ck >= min_cos and ms[k] > prm[I_GLOSS_GATE] * rho * ck:
                            glossy = True
                            break
                if glossy:
                    n0[0], n0[1], n0[2] = b[0] / rho, b[1] / rho, b[2] / rho
                    # (the centre pixel's samples only: the neighbours' normals differ where the relief is fine)
                    if _joint_fit(Ls, ms, vs, K, v, n0, prm, refine, js, jc, wk, warm) and jc[2] > 0:
                        # The albedo is the model's diffuse level (the lobe's flank line at w = 0: fs = 1).
                        joint = True
                        prev2[0], prev2[1], prev2[2], prev2[3] = prev1[0], prev1[1], prev1[2], prev1[3]
                        prev1[0], prev1[1], prev1[2], prev1[3] = n0[0], n0[1], n0[2], jc[3]
                        col2, col1 = col1, c
                        b[0], b[1], b[2] = n0[0] * jc[2], n0[1] * jc[2], n0[2] * jc[2]
                        cnt = 0
                        for i in range(ns):
                            sel[i] = js[i] if i < K else False
                            cnt += 1 if sel[i] else 0
            rho = math.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
            if not rho > 0.0:
                continue
            nx, ny, nz = b[0] / rho, b[1] / rho, b[2] / rho
            o[0], o[1], o[2] = nx, ny, nz
            o[6] = cnt
            o[25] = 1.0
            # RGB albedo from the same subset, and the fit's residual (in units of l.n).
            if joint:
                nv = nx * v[0] + ny * v[1] + nz * v[2]
                mx, my, mz = 2 * nv * nx - v[0], 2 * nv * ny - v[1], 2 * nv * nz - v[2]
                _albedo_joint(Ls, Is, ms, sel, ns, nx, ny, nz, mx, my, mz, rho, jc, cnt, o)
            else:
                _albedo_lambert(Ls, Is, ms, sel, ns, nx, ny, nz, rho, cnt, o)
            # Step 2: the specular quotient of every lamp (centre pixel samples are the first K). And the ambient
            # level: the mean light of the lamps behind the surface (l.n <= 0), which give it no direct light, so
            # what they show is the light the room and the object itself send back (relighting's floor).
            qmax = 0.0
            e0 = e1 = e2 = 0.0
            na = 0
            for k in range(K):
                ck = L[0, k] * nx + L[1, k] * ny + L[2, k] * nz
                qk = ms[k] / (rho * max(ck, 1e-12)) if fin[k] & (ck >= min_cos) else np.nan
                q[k] = qk
                qmax = max(qmax, qk) if qk == qk else qmax
                behind = vs[k] & (ck <= 0.0)
                e0 += Is[0, k] if behind else 0.0
                e1 += Is[1, k] if behind else 0.0
                e2 += Is[2, k] if behind else 0.0
                na += 1 if behind else 0
            o[12] = qmax
            if na > 0:
                o[32], o[33], o[34] = max(e0 / na, 0.0), max(e1 / na, 0.0), max(e2 / na, 0.0)
            if want_q:
                for k in range(K):
                    qout[ro, c, k] = q[k]
            # Step 3: the specular vector from the quotient-weighted lamps within the cone around the mirror.
            nv = nx * v[0] + ny * v[1] + nz * v[2]
            mx, my, mz = 2 * nv * nx - v[0], 2 * nv * ny - v[1], 2 * nv * nz - v[2]
            sx = sy = sz = sw = 0.0
            for k in range(K):          # (selected by value, not by branch: the loop vectorises)
                inc = math.isfinite(q[k]) & (L[0, k] * mx + L[1, k] * my + L[2, k] * mz >= cos_spec)
                qk = q[k] if inc else 0.0
                # clipped samples point the right way but would wash the colour out toward white
                wq[k] = qk if vs[k] else 0.0
                sx += qk * L[0, k]
                sy += qk * L[1, k]
                sz += qk * L[2, k]
                sw += qk
            sn = math.sqrt(sx * sx + sy * sy + sz * sz)
            if sw > 0 and sn > 0:
                sx, sy, sz = sx / sn, sy / sn, sz / sn
            else:
                sx, sy, sz = mx, my, mz
            o[26], o[27], o[28] = sx, sy, sz
            hx, hy, hz = sx + v[0], sy + v[1], sz + v[2]
            hn = math.sqrt(hx * hx + hy * hy + hz * hz)
            hx, hy, hz = hx / hn, hy / hn, hz / hn
            o[13], o[14], o[15] = hx, hy, hz
            o[16] = math.acos(min(1.0, max(-1.0, hx * nx + hy * ny + hz * nz))) * _DEG
            # Step 4: the specular colour: the same weights on what the R, G, B values exceed the diffuse part by.
            swc = c0 = c1 = c2 = 0.0
            a0, a1, a2 = o[3], o[4], o[5]
            for k in range(K):
                swc += wq[k]
                pos = wq[k] > 0         # (an unweighted sample's colour may be NaN: selected, not multiplied)
                ck = L[0, k] * nx + L[1, k] * ny + L[2, k] * nz
                c0 += wq[k] * max(Is[0, k] - a0 * ck, 0.0) if pos else 0.0
                c1 += wq[k] * max(Is[1, k] - a1 * ck, 0.0) if pos else 0.0
                c2 += wq[k] * max(Is[2, k] - a2 * ck, 0.0) if pos else 0.0
            if swc > 0:
                o[17], o[18], o[19] = c0 / swc, c1 / swc, c2 / swc
            # Step 5: the lobe, fitted to the quotients against the angle from the axis.
            if axis_mirror:
                ax, ay, az = mx, my, mz
            else:
                ax, ay, az = sx, sy, sz
            o[29], o[30], o[31] = ax, ay, az
            wall = aw[0]          # (free after step 1) every lamp's angle, in a loop that vectorises, then packed
            for k in range(K):
                wall[k] = _acos_deg(L[0, k] * ax + L[1, k] * ay + L[2, k] * az)
            nl = 0
            for k in range(K):
                # (packed without a branch; q is NaN or finite, and NaN >= x is false)
                lw[nl] = wall[k]
                lq[nl] = q[k]
                nl += 1 if vs[k] & (q[k] >= lobe_min_q) else 0
            if joint and axis_mirror and nl >= 4:
                # The joint fit already fitted this lobe about this axis, to the same samples (in intensity, i.e.
                # quotients weighted by (rho l.n)^2): report it rather than fit it again; fs = 1 by its albedo.
                pa, fa, ps = jc[0] / jc[2], jc[1] / (90.0 * jc[2]), jc[3]
                se = 0.0
                for i in range(nl):
                    t = lw[i] / ps
                    e = lq[i] - (pa / (1.0 + t * t) + fa * lw[i] + 1.0)
                    se += e * e
                o[20], o[21], o[22], o[23], o[24] = pa, ps, fa, 1.0, math.sqrt(se / nl)
            elif _fit_lobe(lw, lq, nl, prm[I_PS_MIN], prm[I_PS_MAX], res, bt, mo):
                o[20], o[21], o[22], o[23], o[24] = res[0], res[1], res[2], res[3], res[4]
            else:
                o[20], o[21], o[22], o[23], o[24] = np.nan, np.nan, np.nan, np.nan, np.nan
            if want_v:
                _visibility_levels(q, vs, wall, K, o[20], o[21], o[22], o[23], wq, vis[ro, c])
            # The quotient histogram, on one pixel in HIST_STRIDE^2 (a logarithm per lamp and pixel cost as much
            # as the rest of steps 2-4; the distribution of a subsample is the same), counted per row.
            if hist_row and c % HIST_STRIDE == 0:
                for k in range(K):
                    if q[k] > 0:
                        bi = int((math.log10(q[k]) - HIST_LO) / (HIST_HI - HIST_LO) * nb)
                        hrow[min(max(bi, 0), nb - 1)] += 1
        for j in range(nb):
            hist[ro, j] = hrow[j]
        plane = nout * W
        for c in range(W):
            p = ro * W + c
            for j in range(NCH):
                out[plane * _CH_LO[j] + p * _CH_N[j] + (j - _CH_LO[j])] = orow[c, j]


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _visibility_levels(q, vs, w, K, pa, ps, fa, fs, ratio, dest):
    """Each lamp's visibility at a pixel, packed VIS_BITS per lamp into dest (lamp k at bits VIS_BITS * (k %
    VIS_PER_BYTE) of byte k // VIS_PER_BYTE): the light measured over the light the fitted model predicts, q_k /
    f(w_k), clipped to [0, 1] and rounded to VIS_TOP + 1 levels. It is what the model cannot know — a cast shadow,
    a penumbra, a highlight its one lobe overshoots — kept so that relighting can carry it between the lamps.
    Undefined quotients (attached shadow, l.n below min_cos) and clipped samples count as fully visible.
    ratio (K,): scratch."""
    lobe = math.isfinite(pa) and math.isfinite(ps) and ps > 0.0
    ips = 1.0 / ps if lobe else 0.0
    if not lobe:
        pa = fa = 0.0
        fs = 1.0
    for k in range(K):          # (no branch on the lamp: this loop vectorises)
        u = w[k] * ips
        f = pa / (1.0 + u * u) + fa * w[k] + fs
        f = f if f > 0.05 else 1.0       # a lobe fit far off at this angle: judge against the diffuse level
        r = q[k] / f
        ratio[k] = r if vs[k] and r < 1.0 else 1.0     # (NaN < 1 is false: undefined counts as visible)
    for j in range(dest.shape[0]):
        acc = 0
        for t in range(VIS_PER_BYTE):
            k = j * VIS_PER_BYTE + t
            lev = int(max(ratio[k], 0.0) * VIS_TOP + 0.5) if k < K else VIS_TOP
            acc |= lev << (VIS_BITS * t)
        dest[j] = acc


@njit(cache=True, inline="always", fastmath=True)
def _visibility(vis, r, c, vidx, vw, j):
    """Light j's visibility at pixel (r, c): its nearest fitted lamps' levels (vidx[j]), weighted vw[j]."""
    s = 0.0
    for i in range(vidx.shape[1]):
        k = vidx[j, i]
        lev = (vis[r, c, k // VIS_PER_BYTE] >> (VIS_BITS * (k % VIS_PER_BYTE))) & VIS_TOP
        s += vw[j, i] * lev
    return s / VIS_TOP


def group_views(out: np.ndarray, nout: int, W: int) -> dict:
    """fit_strip's flat `out` as one (nout, W, channels) array per channel group of CH (views, no copy)."""
    plane = nout * W
    return {g: out[plane * lo:plane * hi].reshape(nout, W, hi - lo) for g, (lo, hi) in CH.items()}


@njit(cache=True, inline="always", fastmath=True)
def _excess_colour(a0, a1, a2, s0, s1, s2, wmono):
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
    light_rows = np.ascontiguousarray(lights.T)   # (3, J): _pixel_geometry's layout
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
                    px, py, pz = _pinhole_point(r, c, G)
                _pixel_geometry(px, py, pz, G, light_rows, J, L, fall, v)
            nx, ny, nz = normal[r, c, 0], normal[r, c, 1], normal[r, c, 2]
            a0, a1, a2 = albedo[r, c, 0], albedo[r, c, 1], albedo[r, c, 2]
            s0, s1, s2 = spec_colour[r, c, 0], spec_colour[r, c, 1], spec_colour[r, c, 2]
            s0, s1, s2 = _excess_colour(a0, a1, a2, s0, s1, s2, wmono)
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
                    e *= _visibility(vis, r, c, vidx, vw, j)
                f1 = 0.0
                if has_lobe:
                    w = _acos_deg(L[0, j] * ax + L[1, j] * ay + L[2, j] * az)
                    t = w / ps
                    f1 = pa / (1.0 + t * t) + fa * w + fs - 1.0
                o0 += max(e * gains[j, 0] * max(a0 + f1 * s0, 0.0), d0)
                o1 += max(e * gains[j, 1] * max(a1 + f1 * s1, 0.0), d1)
                o2 += max(e * gains[j, 2] * max(a2 + f1 * s2, 0.0), d2)
            out[r, c, 0] = o0
            out[r, c, 1] = o1
            out[r, c, 2] = o2
