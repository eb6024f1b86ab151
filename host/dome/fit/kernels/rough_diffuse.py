"""A matte pixel's normal under rough diffuse reflection (Oren-Nayar's qualitative model), which brightens toward
the camera as a surface tilts away from it: fitted by Gauss-Newton over the normal with the model's two linear
coefficients solved inside, and kept where it explains the samples better than Lambert's law by more than its extra
parameter costs (BIC)."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .layout import DEG, FAST, I_EXCLUDE_CONE_DEG, I_MIN_COS, I_Q_LO
from .linalg import solve2
from .lobe import lambert_sse, tangent_normal


@njit(cache=True, fastmath=FAST, error_model="numpy")
def rough_eval(L, m, S, n, nvec, v, min_cos, coef, pred):
    """The model m = (l.n) (A + B max(cos dphi, 0) sin(alpha) tan(beta)) (alpha, beta: the larger and the smaller
    of the angles of incidence and of view; dphi: their azimuths' difference about n) at normal nvec, A and B >= 0
    solved by least squares over the samples S with l.n >= min_cos. coef <- (A, B); pred (n,) <- each sample's
    prediction (0 for those the normal does not face). Returns the sum of squared residuals (inf: undetermined)."""
    nx, ny, nz = nvec[0], nvec[1], nvec[2]
    nv = max(min(nx * v[0] + ny * v[1] + nz * v[2], 1.0), 1e-6)
    vpx, vpy, vpz = v[0] - nv * nx, v[1] - nv * ny, v[2] - nv * nz
    vpn = math.sqrt(vpx * vpx + vpy * vpy + vpz * vpz)
    a00 = a01 = a11 = y0 = y1 = mm = 0.0
    for i in range(n):
        c = L[0, i] * nx + L[1, i] * ny + L[2, i] * nz
        use = S[i] & (c >= min_cos)
        c = min(max(c, 1e-6), 1.0)
        lpx, lpy, lpz = L[0, i] - c * nx, L[1, i] - c * ny, L[2, i] - c * nz
        den = math.sqrt(lpx * lpx + lpy * lpy + lpz * lpz) * vpn
        cphi = (lpx * vpx + lpy * vpy + lpz * vpz) / den if den > 1e-9 else 0.0
        # sin(alpha) tan(beta) from the cosines (alpha: the larger angle, the smaller cosine), without arccos
        clo, chi = min(c, nv), max(c, nv)
        x0 = c
        x1 = c * max(cphi, 0.0) * math.sqrt(1.0 - clo * clo) * math.sqrt(1.0 - chi * chi) / chi
        pred[i] = x1                        # (the B column, until the coefficients are known)
        w = 1.0 if use else 0.0
        a00 += w * x0 * x0
        a01 += w * x0 * x1
        a11 += w * x1 * x1
        y0 += w * x0 * m[i]
        y1 += w * x1 * m[i]
        mm += w * m[i] * m[i]
    if not a00 > 0.0:
        return np.inf
    if not (solve2(a00, a01, a11, y0, y1, coef) and coef[1] >= 0.0 and coef[0] >= 0.0):
        coef[0], coef[1] = y0 / a00, 0.0
    A, B = coef[0], coef[1]
    for i in range(n):
        c = max(L[0, i] * nx + L[1, i] * ny + L[2, i] * nz, 0.0)
        pred[i] = A * c + B * pred[i]
    quad = A * A * a00 + 2 * A * B * a01 + B * B * a11
    return max(mm - 2 * (A * y0 + B * y1) + quad, 0.0)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def rough_fit(L, m, valid, n, v, nvec, prm, S, coef, wk):
    """Fit the normal nvec (the start on entry) under the rough diffuse model to the valid samples the normal
    faces, outside the exclusion cone around its mirror direction (a weak gloss) and not in cast shadow (measured
    below q_lo times the model), re-chosen on each of three passes. On success nvec <- the normal, coef <- (A, B),
    S <- the samples used, and True where the model's BIC is below Lambert's on those samples. wk: scratch
    (6, >= max(n, 7))."""
    min_cos, q_lo = prm[I_MIN_COS], prm[I_Q_LO]
    cos_ex = math.cos(prm[I_EXCLUDE_CONE_DEG] / DEG)
    pred, pa, pb, ptrial = wk[0], wk[1], wk[2], wk[3]
    cur = wk[4, 0:3]
    trial = wk[4, 3:6]
    ct = wk[5, 0:2]
    step = wk[5, 2:4]
    cur[0], cur[1], cur[2] = nvec[0], nvec[1], nvec[2]
    for i in range(n):
        S[i] = valid[i]
    h = 1e-4                                # (radians: the finite differences' step)
    sse = np.inf
    cnt = 0
    for p_i in range(3):
        if p_i == 0:
            rough_eval(L, m, S, n, cur, v, min_cos, coef, pred)
        # (later passes: pred holds the predictions at cur, where the last pass's steps ended)
        nvd = cur[0] * v[0] + cur[1] * v[1] + cur[2] * v[2]
        mx, my, mz = 2 * nvd * cur[0] - v[0], 2 * nvd * cur[1] - v[1], 2 * nvd * cur[2] - v[2]
        cnt = 0
        for i in range(n):
            c = L[0, i] * cur[0] + L[1, i] * cur[1] + L[2, i] * cur[2]
            d = L[0, i] * mx + L[1, i] * my + L[2, i] * mz
            S[i] = valid[i] & (c >= min_cos) & (d < cos_ex) & ~((pred[i] > 0) & (m[i] < q_lo * pred[i]))
            cnt += 1 if S[i] else 0
        if cnt < 8:
            return False
        sse = rough_eval(L, m, S, n, cur, v, min_cos, coef, pred)
        if not sse < np.inf:
            return False
        lam = 1e-3
        for _it in range(8):
            # Gauss-Newton on the projected residuals (their Jacobian by forward differences: the model's max and
            # min make the analytic one piecewise; two more evaluations per step).
            tangent_normal(cur, h, 0.0, trial)
            rough_eval(L, m, S, n, trial, v, min_cos, ct, pa)
            tangent_normal(cur, 0.0, h, trial)
            rough_eval(L, m, S, n, trial, v, min_cos, ct, pb)
            j00 = j01 = j11 = g0 = g1 = 0.0
            for i in range(n):
                w = 1.0 if S[i] else 0.0
                da, db = w * (pa[i] - pred[i]) / h, w * (pb[i] - pred[i]) / h
                r = w * (m[i] - pred[i])
                j00 += da * da
                j01 += da * db
                j11 += db * db
                g0 += da * r
                g1 += db * r
            improved = False
            sa = sb = gain = 0.0
            for _t in range(5):
                if not solve2(j00 * (1 + lam) + 1e-12, j01, j11 * (1 + lam) + 1e-12, g0, g1, step):
                    lam *= 10.0
                    continue
                sa, sb = max(-0.2, min(0.2, step[0])), max(-0.2, min(0.2, step[1]))
                tangent_normal(cur, sa, sb, trial)
                st = rough_eval(L, m, S, n, trial, v, min_cos, ct, ptrial)
                if st < sse:
                    cur[0], cur[1], cur[2] = trial[0], trial[1], trial[2]
                    coef[0], coef[1] = ct[0], ct[1]
                    for i in range(n):
                        pred[i] = ptrial[i]
                    gain = sse - st
                    sse = st
                    lam = max(lam / 3.0, 1e-7)
                    improved = True
                    break
                lam *= 4.0
            if not improved or abs(sa) + abs(sb) < 1e-5 or gain < 0.01 * sse / max(cnt - 4, 1):
                break
    if cur[0] * v[0] + cur[1] * v[1] + cur[2] * v[2] <= 0.0 or not coef[1] > 0.0:
        return False
    # BIC: n ln(sse) + k ln(n), the model's k (two angles, A, B) one more than Lambert's (the vector b).
    slam = lambert_sse(L, m, S, n, wk[5, 4:7])
    if not (sse > 0.0 and slam > 0.0 and cnt * math.log(sse / slam) + math.log(cnt) < 0.0):
        return False
    nvec[0], nvec[1], nvec[2] = cur[0], cur[1], cur[2]
    return True
