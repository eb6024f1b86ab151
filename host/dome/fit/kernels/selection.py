"""Sample selection for the per-pixel regression: order statistics without sorting, the cumulative band (the paper's),
and the adaptive selection that drops shadows and highlights by the quotient against the current fit."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .layout import (DEG, FAST, I_CONVERGE_DEG, I_DARK_LEVEL, I_EXCLUDE_CONE_DEG, I_INIT_RANK_HI, I_INIT_RANK_LO,
                     I_ITERATIONS, I_MIN_COS, I_MIN_SAMPLES, I_Q_HI, I_Q_LO)
from .linalg import lambert_lsq

RANK_BY_COUNTING = 160                # up to this many samples, ranks are counted (O(n^2) but vectorised)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def select_cumulative(m, valid, n, lo, hi, sel, minsamp):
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


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def rank_counts(a, n, x):
    """(#(a[j] <= x), #(a[j] < x)) over a[:n]: x's rank range, by counting without branches (the loop vectorises;
    for 64 samples it is cheaper than any selection)."""
    n_le = 0
    n_lt = 0
    for j in range(n):
        n_le += 1 if a[j] <= x else 0
        n_lt += 1 if a[j] < x else 0
    return n_le, n_lt


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def count_below(a, n, x):
    """#(a[j] < x) over a[:n], without branches (the loop vectorises)."""
    n_lt = 0
    for j in range(n):
        n_lt += 1 if a[j] < x else 0
    return n_lt


_BITS_INF = 0x7FF0000000000000          # +inf as an int64 bit pattern


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def split_below(a, n, x):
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


@njit(cache=True, fastmath=FAST, error_model="numpy")
def order_statistic(a, n, r, x):
    """The r-th smallest (from 0, ties counted) of a[:n] (r < n), by walking from the guess x one distinct value
    at a time: exact whatever the guess, and a few passes when it is near (a neighbouring pixel's value).
    a and x are the bit patterns (int64) of non-negative floats or +inf, which order as the floats do. The r-th
    smallest is the value v with #(a < v) <= r < #(a <= v)."""
    n_lt, above, below = split_below(a, n, x)
    if n_lt == r:
        return above
    if n_lt == r + 1:
        return below
    if n_lt < r:
        # Up: `above` (the least value >= x) has n_lt below it; it is the one if more than r are <= it.
        while True:
            n_le, nxt, _ = split_below(a, n, above + 1)
            if n_le > r:
                return above
            above = nxt
    # Down: `below` (the greatest value < x) has more than r at or below it; it is the one if at most r are < it.
    while True:
        n_lt, _, nxt = split_below(a, n, below)
        if n_lt <= r:
            return below
        below = nxt


@njit(cache=True, fastmath=FAST, error_model="numpy")
def kth_smallest(a, n, k, tmp):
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


@njit(cache=True, fastmath=FAST, error_model="numpy")
def adaptive_select(L, m, valid, n, K, v, prm, sel, newsel, prev, b, aw, bt, band):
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
            bandb[0] = order_statistic(keyb, n, lo, bandb[0])
            bandb[1] = order_statistic(keyb, n, hi - 1, bandb[1])
        else:
            # By counting: the r-th smallest (from 0, ties included) is the largest value with at most r smaller
            # ones (one comparison per pair; ranking each sample by #(<=) and #(<) took two).
            tlo, thi = -np.inf, -np.inf
            for i in range(n):
                n_lt = count_below(key, n, key[i])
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
            n_le, n_lt = rank_counts(dev, K, dev[k])
            x = dev[k]
            tlo = x if n_lt <= klo < n_le else tlo
            thi = x if n_lt <= khi - 1 < n_le else thi
    for i in range(n):
        sel[i] = (key[i] != np.inf) & (key[i] >= tlo) & (key[i] <= thi)
    if not lambert_lsq(L, m, sel, n, b):
        for i in range(n):
            sel[i] = key[i] != np.inf
        if not lambert_lsq(L, m, sel, n, b):
            return 0
    min_cos = prm[I_MIN_COS]
    cos_cone = math.cos(prm[I_EXCLUDE_CONE_DEG] / DEG)
    q_lo, q_hi = prm[I_Q_LO], prm[I_Q_HI]
    cos2_tol = math.cos(prm[I_CONVERGE_DEG] / DEG) ** 2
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
                        n_le, n_lt = rank_counts(dev, n, dev[i])
                        if n_lt <= kk < n_le:
                            t = dev[i]
                else:
                    t = kth_smallest(dev, n, kk, tmp)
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
        if not lambert_lsq(L, m, sel, n, bt):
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
