"""The specular lobe: the 1-D fit of quotients against the angle from its axis (Lorentzian peak, linear flank), and the
joint fit of normal and lobe together for glossy pixels (variable projection, Levenberg-Marquardt)."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .layout import (DEG, FAST, I_JOINT_GAIN, I_JOINT_REL_MAX, I_LM_DAMPING, I_LM_ITERATIONS, I_MIN_COS, I_PS_MAX,
                     I_PS_MIN, I_Q_LO)
from .linalg import acos_deg, lambert_lsq, solve3


# The microfacet form's lobe, the squared Lorentzian 1 / (1 + (w/ps)^2)^2, has the half maximum of the Lorentzian
# of half width ps at ps * sqrt(sqrt(2) - 1): its ps for the same width is the Lorentzian's times this.
MF_WIDTH = 1.0 / math.sqrt(math.sqrt(2.0) - 1.0)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def fit_lobe(w, q, n, ps_min, ps_max, res, beta, mo):
    """Fit q = pa / (1 + (w/ps)^2) + fa*w + fs: for a fixed ps the model is linear in (pa, fa, fs), so search ps
    (log grid, then golden section) with a linear solve inside. res <- (pa, ps, fa, fs, rms); beta (3,), mo (6,):
    scratch. False if < 4 samples."""
    if n < 4:
        return False
    lobe_moments(w, q, n, mo)
    best_sse, best_ps = np.inf, ps_min
    ngrid = 14
    step = math.exp(math.log(ps_max / ps_min) / (ngrid - 1))
    ps = ps_min
    for g in range(ngrid):
        sse = lobe_sse(w, q, n, ps, mo, beta)
        if sse < best_sse:
            best_sse, best_ps = sse, ps
        ps *= step
    a, bb = max(ps_min, best_ps / step), min(ps_max, best_ps * step)
    gr = 0.6180339887498949
    x1 = bb - gr * (bb - a)
    x2 = a + gr * (bb - a)
    f1 = lobe_sse(w, q, n, x1, mo, beta)
    f2 = lobe_sse(w, q, n, x2, mo, beta)
    for _ in range(8):
        if f1 < f2:
            bb, x2, f2 = x2, x1, f1
            x1 = bb - gr * (bb - a)
            f1 = lobe_sse(w, q, n, x1, mo, beta)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + gr * (bb - a)
            f2 = lobe_sse(w, q, n, x2, mo, beta)
    ps = x1 if f1 < f2 else x2
    if min(f1, f2) > best_sse:
        ps = best_ps
    sse = lobe_sse(w, q, n, ps, mo, beta)
    res[0], res[1], res[2], res[3] = beta[0], ps, beta[1], beta[2]
    res[4] = math.sqrt(max(sse, 0.0) / n)
    return True


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def solve_lobe(a00, a01, a02, a11, a12, a22, y0, y1, y2, coef):
    """Least squares for (peak, flank slope, flank offset) from the normal equations, the peak kept >= 0 (with
    no peak, or an inverted one, the flank line alone). False when even the line is undetermined."""
    if solve3(a00, a01, a02, a11, a12, a22, y0, y1, y2, coef) and coef[0] >= 0.0:
        return True
    coef[0] = 0.0
    det = a11 * a22 - a12 * a12
    if not det > 1e-12 * a11 * a22:
        return False
    coef[1] = (a22 * y1 - a12 * y2) / det
    coef[2] = (a11 * y2 - a12 * y1) / det
    return True


@njit(cache=True, fastmath=FAST, error_model="numpy")
def lobe_moments(w, q, n, mo):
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


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def lobe_sse(w, q, n, ps, mo, beta):
    """Linear least squares of (pa, fa, fs) for a fixed ps (pa kept >= 0); returns the sum of squared residuals
    (from the normal equations: one pass over the ps-dependent sums; mo from lobe_moments)."""
    a00 = a01 = a02 = y0 = 0.0
    ips2 = 1.0 / (ps * ps)
    for i in range(n):
        g = 1.0 / (1.0 + w[i] * w[i] * ips2)
        a00 += g * g
        a01 += g * w[i]
        a02 += g
        y0 += g * q[i]
    return lobe_solve_sse(a00, a01, a02, y0, mo, beta)


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def lobe_solve_sse(a00, a01, a02, y0, mo, beta):
    """Solve the lobe's linear coefficients from the ps-dependent sums and the moments mo; beta <- (pa, fa, fs);
    returns the sum of squared residuals."""
    a11, a12, a22, y1, y2, qq = mo[0], mo[1], mo[2], mo[3], mo[4], mo[5]
    if not solve_lobe(a00, a01, a02, a11, a12, a22, y0, y1, y2, beta):
        beta[0], beta[1], beta[2] = 0.0, 0.0, y2 / a22
    b0, b1, b2 = beta[0], beta[1], beta[2]
    quad = b0 * b0 * a00 + b1 * b1 * a11 + b2 * b2 * a22 + 2 * (b0 * b1 * a01 + b0 * b2 * a02 + b1 * b2 * a12)
    return max(qq - 2 * (b0 * y0 + b1 * y1 + b2 * y2) + quad, 0.0)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def compact_samples(L, m, S, n, C):
    """The samples S of (L, m) packed into the rows of C (4, >= n): lx, ly, lz, m, so the joint fit's loops run
    over contiguous arrays without branches (the compiler vectorises them). Returns their number."""
    j = 0
    for i in range(n):
        # (written every time, kept by advancing j: no branch to mispredict on a random selection)
        C[0, j], C[1, j], C[2, j], C[3, j] = L[0, i], L[1, i], L[2, i], m[i]
        j += 1 if S[i] else 0
    return j


@njit(cache=True, fastmath=FAST, error_model="numpy")
def joint_eval(C, nc, nvec, v, ps, mf, coef, keep):
    """The model m = (l.n) * (c0 g(w; ps) + c1 w/90 + c2), g = 1 / (1 + (w/ps)^2) (the paper's Lorentzian lobe
    in quotient units), or with mf the microfacet form m = c0 g(w; ps)^2 + (l.n) (c1 w/90 + c2) (for l.n > 0): a
    lobe of GGX's shape, whose tail falls as w^-4, and not weighted by l.n, as a Cook-Torrance lobe is not
    (D G F / (4 n.l n.v) times the image's n.l). w: the angle (degrees) from the mirror direction of nvec: solve c by least squares over the nc packed samples C (c0 >= 0) and return the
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
        w = acos_deg(d)
        t = w * ips
        h = 1.0 / (1.0 + t * t)
        gg = h * (h if mf else 1.0)
        keep[0, i], keep[1, i], keep[2, i], keep[3, i] = c, w, d, gg
        x0 = (gg if mf else c * gg) if c > 0.0 else 0.0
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
    if not solve_lobe(a00, a01, a02, a11, a12, a22, y0, y1, y2, coef):
        coef[0], coef[1], coef[2] = 0.0, 0.0, 0.0       # (defined, not what an earlier solve left)
        return np.inf
    c0, c1, c2 = coef[0], coef[1], coef[2]
    quad = (c0 * c0 * a00 + c1 * c1 * a11 + c2 * c2 * a22
            + 2 * (c0 * c1 * a01 + c0 * c2 * a02 + c1 * c2 * a12))
    return max(mm - 2 * (c0 * y0 + c1 * y1 + c2 * y2) + quad, 0.0)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def joint_normal_equations(C, nc, nvec, v, ps, mf, coef, A, g, z, keep):
    """Gauss-Newton normal equations for (tangent angles a, b of the normal; log ps) at fixed coefficients, over
    the nc packed samples C: A = D^T D, g = D^T r with D = d model / d theta (analytic), r the residuals.
    keep: what joint_eval kept at this point (nvec, ps; its coefficients are coef). z: scratch (3,)."""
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
    pw = 2.0 if mf else 1.0      # g = h^pw, h = 1 / (1 + t^2): dg/dt = -2 pw t h^(pw+1), dg/dlog ps = 2 pw t^2 h^(pw+1)
    b00 = b01 = b02 = b10 = b11 = b12 = b20 = b21 = b22 = 0.0
    a00 = a01 = a02 = a11 = a12 = a22 = g0 = g1 = g2 = 0.0
    for i in range(nc):
        lx, ly, lz, mi = C[0, i], C[1, i], C[2, i], C[3, i]
        c, w, d, gg = keep[0, i], keep[1, i], keep[2, i], keep[3, i]
        t = w * ips
        h = 1.0 / (1.0 + t * t)
        gh = gg * h * pw
        lit = 1.0 if c > 0.0 else 0.0
        cl = lit if mf else c                  # what the lobe is multiplied by
        shape = (0.0 if mf else c0 * gg) + c1 * w * (1.0 / 90.0) + c2     # (the part multiplied by l.n)
        r = mi - c * shape - (c0 * gg * lit if mf else 0.0)
        dw_dd = -DEG / max(math.sqrt(1.0 - d * d), 1e-3)
        dmodel_dw = cl * c0 * (-2.0 * t * ips) * gh + c * c1 * (1.0 / 90.0)
        da = (lx * tx + ly * ty + lz * tz) * shape * lit + dmodel_dw * dw_dd * (lx * dmax + ly * dmay + lz * dmaz)
        db = (lx * ux + ly * uy + lz * uz) * shape * lit + dmodel_dw * dw_dd * (lx * dmbx + ly * dmby + lz * dmbz)
        du = cl * c0 * 2.0 * t * t * gh
        x0, x1 = cl * gg, c * w * (1.0 / 90.0)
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
    if solve3(m00, m01, m02, m11, m12, m22, b00, b10, b20, z):
        A[0, 0] -= b00 * z[0] + b10 * z[1] + b20 * z[2]
        A[0, 1] -= b01 * z[0] + b11 * z[1] + b21 * z[2]
        A[0, 2] -= b02 * z[0] + b12 * z[1] + b22 * z[2]
    if solve3(m00, m01, m02, m11, m12, m22, b01, b11, b21, z):
        A[1, 1] -= b01 * z[0] + b11 * z[1] + b21 * z[2]
        A[1, 2] -= b02 * z[0] + b12 * z[1] + b22 * z[2]
    if solve3(m00, m01, m02, m11, m12, m22, b02, b12, b22, z):
        A[2, 2] -= b02 * z[0] + b12 * z[1] + b22 * z[2]


@njit(cache=True, fastmath=FAST, error_model="numpy")
def tangent_normal(n0, a, b, out):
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


@njit(cache=True, fastmath=FAST, error_model="numpy")
def lambert_sse(L, m, S, n, b):
    """Sum of squared residuals of the best Lambertian fit m = l.b over samples S (b: scratch (3,))."""
    if not lambert_lsq(L, m, S, n, b):
        return np.inf
    sse = 0.0
    for i in range(n):
        if S[i]:
            e = m[i] - (L[0, i] * b[0] + L[1, i] * b[1] + L[2, i] * b[2])
            sse += e * e
    return sse


@njit(cache=True, fastmath=FAST, error_model="numpy")
def joint_fit(L, m, valid, n, v, nvec, prm, passes, mf, S, jc, wk, warm):
    """Levenberg-Marquardt over (normal: two tangent angles, log ps) with the lobe's linear coefficients solved
    at every trial (variable projection; the Gauss-Newton step from the analytic Jacobian at fixed coefficients).
    mf: the model's form (False: the Lorentzian lobe, True: the microfacet form; joint_eval).
    nvec: the start on entry, the fitted normal on success; jc <- (c0, c1, c2, ps, mf, sum of squared residuals,
    samples). Samples: valid, l.n >= min_cos,
    and not in cast shadow (measured below q_lo times the model), re-chosen on each pass.
    warm (5,): (normal, ps as a Lorentzian's, 1) proposed from the joint fits of the pixels to the left, or warm[4] = 0 for none:
    the start where it fits this pixel's samples better than nvec does at the same ps (neighbours' normals differ
    little on most of a surface, and from there the fit converges in fewer steps, without the search for a ps).
    wk: scratch (27, >= max(n, 6)) float64, allocated once per row (allocating per pixel cost as much as the
    arithmetic)."""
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
        nc = compact_samples(L, m, S, n, C)
        trial[0], trial[1], trial[2] = warm[0], warm[1], warm[2]
        # (a start whose model cannot be solved at all is no start)
        ps_warm = warm[3] * (MF_WIDTH if mf else 1.0)
        s_warm = joint_eval(C, nc, trial, v, ps_warm, mf, ctrial, kc)
        if s_warm < np.inf and s_warm <= joint_eval(C, nc, cur, v, ps_warm, mf, coef, kt):
            cur[0], cur[1], cur[2] = warm[0], warm[1], warm[2]
            ps = ps_warm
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
            wall[i] = acos_deg(L[0, i] * mx + L[1, i] * my + L[2, i] * mz)
            qall[i] = m[i] / max(L[0, i] * cur[0] + L[1, i] * cur[1] + L[2, i] * cur[2], 1e-12)
        nq = 0
        for i in range(n):
            # (packed by advancing nq, without a branch; nq <= i, so the writes stay in bounds)
            ws[nq] = wall[i]
            qs[nq] = qall[i]
            nq += 1 if S[i] else 0
        best = np.inf
        lobe_moments(ws, qs, nq, mo)
        ratio = math.exp(math.log(ps_max / ps_min) / 7)
        p = ps_min
        for k in range(8):
            sse = lobe_sse(ws, qs, nq, p, mo, coef)
            if sse < best:
                best, ps = sse, p
            p *= ratio
        if mf:
            ps *= MF_WIDTH       # (searched as a Lorentzian: the microfacet lobe of the same half width)
    sse = np.inf
    for p_i in range(passes):
        # Samples: the lit, valid ones, minus those far below the current model (cast shadow). (A warm start's
        # coefficients, and a later pass's, are those of the current samples already.)
        if not kept < np.inf:
            nc = compact_samples(L, m, S, n, C)
            kept = joint_eval(C, nc, cur, v, ps, mf, coef, kc)
        nv = cur[0] * v[0] + cur[1] * v[1] + cur[2] * v[2]
        mx, my, mz = 2 * nv * cur[0] - v[0], 2 * nv * cur[1] - v[1], 2 * nv * cur[2] - v[2]
        cnt = 0
        changed = 0
        for i in range(n):
            c = L[0, i] * cur[0] + L[1, i] * cur[1] + L[2, i] * cur[2]
            d = L[0, i] * mx + L[1, i] * my + L[2, i] * mz
            w = acos_deg(d)
            h = 1.0 / (1.0 + (w / ps) ** 2)
            lobe = (h * h if c > 0 else 0.0) if mf else c * h
            pred = coef[0] * lobe + c * (coef[1] * w / 90.0 + coef[2])
            chosen = valid[i] & (c >= min_cos) & ~((pred > 0) & (m[i] < q_lo * pred))
            changed += 1 if chosen != S[i] else 0
            S[i] = chosen
            cnt += 1 if chosen else 0
        if cnt < 8:
            return False
        lam = prm[I_LM_DAMPING]
        if changed > 0 or not kept < np.inf:
            nc = compact_samples(L, m, S, n, C)
            sse = joint_eval(C, nc, cur, v, ps, mf, coef, kc)
        else:
            sse = kept
        if not sse < np.inf:
            return False         # (the model's coefficients are undetermined on these samples: no joint fit)
        for it in range(int(prm[I_LM_ITERATIONS])):
            joint_normal_equations(C, nc, cur, v, ps, mf, coef, A, g, z, kc)
            improved = False
            da = db = du = gain = 0.0
            for _t in range(6):
                if not solve3(A[0, 0] * (1 + lam), A[0, 1], A[0, 2], A[1, 1] * (1 + lam), A[1, 2],
                               A[2, 2] * (1 + lam) + 1e-12, g[0], g[1], g[2], step):
                    lam *= 10.0
                    continue
                da, db = max(-0.2, min(0.2, step[0])), max(-0.2, min(0.2, step[1]))
                du = max(-1.0, min(1.0, step[2]))
                tangent_normal(cur, da, db, trial)
                pt = min(ps_max, max(ps_min, ps * math.exp(du)))
                st = joint_eval(C, nc, trial, v, pt, mf, ctrial, kt)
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
    slam = lambert_sse(L, m, S, n, step)
    if not sse < prm[I_JOINT_GAIN] * slam:
        return False
    # Nor where the lobe does not fit the samples (rms residual over their mean): a lobe of another shape
    # (brushed, anisotropic) is matched by bending the normal.
    msum = 0.0
    for i in range(nc):
        msum += C[3, i]
    if not math.sqrt(sse / nc) < prm[I_JOINT_REL_MAX] * msum / nc:
        return False
    nvec[0], nvec[1], nvec[2] = cur[0], cur[1], cur[2]
    jc[0], jc[1], jc[2], jc[3] = coef[0], coef[1], coef[2], ps
    jc[4], jc[5], jc[6] = 1.0 if mf else 0.0, sse, nc
    return True


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def copy_joint(n_from, jc_from, S_from, n_to, jc_to, S_to, n):
    """One joint fit's result (normal, jc, the samples' choice among the first n) copied over another's."""
    n_to[0], n_to[1], n_to[2] = n_from[0], n_from[1], n_from[2]
    for i in range(7):
        jc_to[i] = jc_from[i]
    for i in range(n):
        S_to[i] = S_from[i]


@njit(cache=True, fastmath=FAST, error_model="numpy")
def choose_lobe(L, m, valid, n, v, b, rho, nvec, prm, passes, fitted, S, jc, wk, warm, n1, jc1, S1):
    """Per pixel, the better of the two forms. On entry nvec, jc and S hold the Lorentzian joint fit (fitted:
    whether it succeeded); the microfacet form is fitted from stage 1's start b / rho (warm: the Lorentzian's
    solution, else the neighbour's), and the one with the smaller residual variance over its samples stays (the
    two have as many parameters, so a criterion that penalises them, BIC or AIC, reduces to this).
    n1, jc1, S1: scratch. Returns whether either succeeded; nvec, jc and S then hold it."""
    if fitted:
        copy_joint(nvec, jc, S, n1, jc1, S1, n)
        warm[0], warm[1], warm[2], warm[3], warm[4] = n1[0], n1[1], n1[2], jc1[3], 1.0
    nvec[0], nvec[1], nvec[2] = b[0] / rho, b[1] / rho, b[2] / rho
    mf_fitted = joint_fit(L, m, valid, n, v, nvec, prm, passes, True, S, jc, wk, warm)
    if fitted and (not mf_fitted or jc1[5] / max(jc1[6] - 5, 1) <= jc[5] / max(jc[6] - 5, 1)):
        copy_joint(n1, jc1, S1, nvec, jc, S, n)
    return fitted or mf_fitted
