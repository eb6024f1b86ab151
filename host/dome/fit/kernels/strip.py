"""fit_strip: steps 1-5 of the per-pixel fit for one strip of the stack (the package docstring has the arrays),
parallel over rows; RGB albedo and residual, and the visibility levels kept for relighting. The kernel takes flat
arrays (numba); fit_strip passes it the three named groups: the strip, what every strip of the fit shares, and
where the maps go."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .layout import (CH_LO, CH_N, C_ALBEDO, C_ALBEDO_LS, C_AMBIENT, C_FA, C_FS, C_LOBE_AXIS, C_LOBE_RMS, C_MODEL,
                     C_NORMAL, C_NORMAL_LS, C_PA, C_PS, C_QUOTIENT_MAX, C_RESIDUAL, C_SPECULAR_ANGLE,
                     C_SPECULAR_COLOUR, C_SPECULAR_NORMAL, C_SPECULAR_VECTOR, C_USED, C_VALID, DEG, FAST, HIST_HI,
                     HIST_LO, HIST_STRIDE, I_BAND_HI, I_BAND_LO, I_CONE_DEG, I_GLOSS_GATE, I_HISTOGRAM_BINS,
                     I_INIT_RANK_HI, I_INIT_RANK_LO, I_JOINT_LOBE, I_LOBE_AXIS, I_LOBE_MIN_Q, I_LOBE_PEAK_ELEV_DEG,
                     I_LOBE_REFINE, I_MATTE_RANK_HI, I_MATTE_RANK_LO, I_MIN_COS, I_MIN_SAMPLES, I_POOL, I_PS_MAX,
                     I_PS_MIN, I_ROUGH_DIFFUSE, I_ROUGH_MIN_TILT_DEG, I_SELECTION, MODEL_LAMBERT, MODEL_LORENTZIAN,
                     MODEL_MICROFACET, MODEL_ROUGH, NCH, VIS_BITS, VIS_PER_BYTE, VIS_TOP)
from .linalg import acos_deg, lambert_lsq
from .lobe import MF_WIDTH, choose_lobe, fit_lobe, joint_fit
from .pixel_light import pinhole_point, pixel_geometry
from .rough_diffuse import rough_fit
from .selection import adaptive_select, select_cumulative


@njit(cache=True, fastmath=FAST, error_model="numpy")
def albedo_lambert(Ls, Is, ms, sel, ns, nx, ny, nz, rho, cnt, o):
    """RGB albedo (o's "albedo" channels) of I_c = A_c (l.n) over the selected samples, and the residual (in units
    of l.n). (Selected by value, not by branch: the loop vectorises; an unselected sample may be NaN.)"""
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
        o[C_ALBEDO], o[C_ALBEDO + 1], o[C_ALBEDO + 2] = s0 / saa, s1 / saa, s2 / saa
    o[C_RESIDUAL] = math.sqrt(se / max(cnt, 1))


@njit(cache=True, fastmath=FAST, error_model="numpy")
def albedo_joint(Ls, Is, ms, sel, ns, nx, ny, nz, mx, my, mz, rho, jc, cnt, o):
    """With the joint model, per channel: I_c = (l.n) * (A_c * (1 + c1/c2 * w/90) + B_c * g(w)) (in the microfacet
    form the lobe's term is B_c * g(w)^2, not weighted by l.n), so the specular part may have its own colour (gold):
    A_c -> the "albedo" channels, and the residual. (mx, my, mz): the mirror direction of the normal (nx, ny, nz);
    jc: the joint fit's (c0, c1, c2, ps, form, ...)."""
    saa = sab = sbb = se = 0.0
    s0 = s1 = s2 = t0 = t1 = t2 = 0.0
    fa, pk, ips = jc[1] / jc[2] / 90.0, jc[0] / jc[2], 1.0 / jc[3]
    mf = jc[4] > 0.5
    for i in range(ns):
        cs = Ls[0, i] * nx + Ls[1, i] * ny + Ls[2, i] * nz
        w = acos_deg(Ls[0, i] * mx + Ls[1, i] * my + Ls[2, i] * mz)
        t = w * ips
        xa = cs * (1.0 + fa * w) if sel[i] else 0.0
        h = 1.0 / (1.0 + t * t)
        xb = ((h * h if cs > 0.0 else 0.0) if mf else cs * h) if sel[i] else 0.0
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
        o[C_ALBEDO] = (sbb * s0 - sab * t0) / det2
        o[C_ALBEDO + 1] = (sbb * s1 - sab * t1) / det2
        o[C_ALBEDO + 2] = (sbb * s2 - sab * t2) / det2
    elif saa > 0:
        o[C_ALBEDO], o[C_ALBEDO + 1], o[C_ALBEDO + 2] = s0 / saa, s1 / saa, s2 / saa
    o[C_RESIDUAL] = math.sqrt(se / max(cnt, 1))


@njit(cache=True, inline="always", fastmath=FAST, error_model="numpy")
def beam_at(beam, gy, gx, fall):
    """fall[k] /= lamp k's beam at grid position (gy, gx) (cell-centre units), bilinear, clamped to the grid."""
    GR, GC = beam.shape[1], beam.shape[2]
    gy = min(max(gy, 0.0), GR - 1.0)
    gx = min(max(gx, 0.0), GC - 1.0)
    r0, c0 = min(int(gy), GR - 2) if GR > 1 else 0, min(int(gx), GC - 2) if GC > 1 else 0
    fy, fx = (gy - r0) if GR > 1 else 0.0, (gx - c0) if GC > 1 else 0.0
    r1, c1 = min(r0 + 1, GR - 1), min(c0 + 1, GC - 1)
    for k in range(beam.shape[0]):
        b = ((beam[k, r0, c0] * (1.0 - fx) + beam[k, r0, c1] * fx) * (1.0 - fy)
             + (beam[k, r1, c0] * (1.0 - fx) + beam[k, r1, c1] * fx) * fy)
        fall[k] /= b


@njit(parallel=True, cache=True, nogil=True, fastmath=FAST, error_model="numpy")
def fit_strip_kernel(pix, pscale, psat, row0, first, nout, G, pts, lamps, gain, wmono, prm, mask, out, hist, qout,
                     vis, beam, height):
    """Steps 1-5 for rows [first, first + nout) of `pix` (image rows row0 + first ...; linear values
    pix * pscale[k]), pixels where mask (nout, W) is nonzero. Strip, FitSetup and StripMaps below name the arguments. psat (K,): a sample of image
    k is clipped from this linear value (the saturation level as stored, times the exposure scaling: clipping
    happens in the camera). pts: (nout, W, 3) surface points (mm) of the output pixels when G[0] = 2
    (the camera model's rays), else an empty array. qout: (nout, W, K) per-lamp quotients (NaN where undefined), or
    an empty array when they are not wanted. vis: (nout, W, ceil(K / VIS_PER_BYTE)) uint8, each lamp's visibility
    (see visibility_levels), or an empty array. beam: (K, GR, GC) each lamp's beam falloff at the centres of a
    GR x GC grid of cells over the image (height rows, W columns), divided out of its samples (bilinear, clamped at
    the outer centres), or (0, 1, 1) for none."""
    want_q = qout.shape[0] > 0
    want_v = vis.shape[0] > 0
    want_b = beam.shape[0] > 0
    GR, GC = beam.shape[1], beam.shape[2]
    K, R, W = pix.shape[0], pix.shape[1], pix.shape[2]
    pool = int(prm[I_POOL])
    mode = int(prm[I_SELECTION])
    nb = int(prm[I_HISTOGRAM_BINS])
    cos_spec = math.cos(prm[I_CONE_DEG] / DEG)
    min_cos = prm[I_MIN_COS]
    lobe_min_q = prm[I_LOBE_MIN_Q]
    axis_mirror = prm[I_LOBE_AXIS] > 0.5
    minsamp = int(prm[I_MIN_SAMPLES])
    refine = int(prm[I_LOBE_REFINE])
    rough = prm[I_ROUGH_DIFFUSE] > 0.5
    cos_rough = math.cos(prm[I_ROUGH_MIN_TILT_DEG] / DEG)
    shapes = int(prm[I_JOINT_LOBE])       # the joint fit's form: 0 Lorentzian, 1 microfacet, 2 best, 3 auto
    sin_peak = math.sin(prm[I_LOBE_PEAK_ELEV_DEG] / DEG)
    matte = prm[I_MATTE_RANK_HI] > 0.0
    lamp_rows = np.ascontiguousarray(lamps.T)     # (3, K): pixel_geometry's layout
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
        jc = np.zeros(7)
        jc1 = np.zeros(7)
        rc = np.zeros(2)
        rwk = np.empty((6, max(K, 8)))
        n1 = np.empty(3)
        js1 = np.empty(NS, dtype=np.bool_)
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
        band_m = np.full(2, np.nan)           # (the matte start's bounds at the last matte pixel)
        prm_m = prm.copy()                    # the parameters with the matte start's rank band
        prm_m[I_INIT_RANK_LO], prm_m[I_INIT_RANK_HI] = prm[I_MATTE_RANK_LO], prm[I_MATTE_RANK_HI]
        b_s = np.empty(3)
        sel_s = np.empty(NS, dtype=np.bool_)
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
                px, py, pz = pinhole_point(rimg, c, G)
            pixel_geometry(px, py, pz, G, lamp_rows, K, L, fall, v)
            if want_b:
                beam_at(beam, (rimg + 0.5) * GR / height - 0.5, (c + 0.5) * GC / W - 0.5, fall)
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
            if lambert_lsq(Ls, ms, sel, K, b):
                rl = math.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
                if rl > 0:
                    o[C_NORMAL_LS], o[C_NORMAL_LS + 1], o[C_NORMAL_LS + 2] = b[0] / rl, b[1] / rl, b[2] / rl
                    o[C_ALBEDO_LS] = rl
            # Step 1: the selected regression.
            glossy = False
            rough_kept = False
            if mode == 0:
                cnt = adaptive_select(Ls, ms, vs, ns, K, v, prm, sel, newsel, prev, b, aw, bt, band)
                ok = cnt >= 3
                # The gloss gate: a lamp whose light is well above the regression's prediction (a lobe to fit).
                rho = math.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2) if ok else 0.0
                if rho > 0:
                    for k in range(K):
                        ck = (L[0, k] * b[0] + L[1, k] * b[1] + L[2, k] * b[2]) / rho
                        if vs[k] and ck >= min_cos and ms[k] > prm[I_GLOSS_GATE] * rho * ck:
                            glossy = True
                            break
                if ok and not glossy and matte:
                    # Matte: the regression again from the lower rank band (kept only if it fits).
                    b_s[0], b_s[1], b_s[2] = b[0], b[1], b[2]
                    for i in range(ns):
                        sel_s[i] = sel[i]
                    cnt_m = adaptive_select(Ls, ms, vs, ns, K, v, prm_m, sel, newsel, prev, b, aw, bt, band_m)
                    if cnt_m >= 3:
                        cnt = cnt_m
                    else:
                        b[0], b[1], b[2] = b_s[0], b_s[1], b_s[2]
                        for i in range(ns):
                            sel[i] = sel_s[i]
                rho = math.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2) if ok else 0.0
                if (ok and not glossy and rough and rho > 0
                        and b[0] * v[0] + b[1] * v[1] + b[2] * v[2] < cos_rough * rho):
                    # Matte and tilted from the camera: rough diffuse reflection (brighter toward the camera than
                    # Lambert's law as the surface tilts away) where it explains the centre pixel's samples better;
                    # its normal, stage 1's level.
                    n0[0], n0[1], n0[2] = b[0] / rho, b[1] / rho, b[2] / rho
                    if rough_fit(Ls, ms, vs, K, v, n0, prm, js, rc, rwk):
                        rough_kept = True
                        b[0], b[1], b[2] = n0[0] * rho, n0[1] * rho, n0[2] * rho
                        cnt = 0
                        for i in range(ns):
                            sel[i] = js[i] if i < K else False
                            cnt += 1 if sel[i] else 0
            elif mode == 1:
                # (the paper's band: over every sample, clipped ones included — they sit above the band)
                cnt = select_cumulative(ms, fin, ns, prm[I_BAND_LO], prm[I_BAND_HI], sel, minsamp)
                ok = cnt >= 3 and lambert_lsq(Ls, ms, sel, ns, b)
            else:
                cnt = 0
                for i in range(ns):
                    sel[i] = vs[i]
                    cnt += 1 if vs[i] else 0
                ok = lambert_lsq(Ls, ms, sel, ns, b)
            if not ok:
                continue
            joint = False
            model = MODEL_ROUGH if rough_kept else MODEL_LAMBERT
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
                # linear coefficients are solved inside), on the lit, unclipped, unshadowed samples. (A glossy
                # pixel's b and rho are the gate's: the matte start ran only where the gate stayed shut.)
                if glossy:
                    n0[0], n0[1], n0[2] = b[0] / rho, b[1] / rho, b[2] / rho
                    # (the centre pixel's samples only: the neighbours' normals differ where the relief is fine)
                    if shapes == 3:
                        # "auto": the microfacet form where the lobe's peak is in the lamps' view (the mirror
                        # direction of stage 1's normal at least lobe_peak_elev_deg above the horizon), else the
                        # Lorentzian, whose l.n weighting serves better where only the lobe's tail is seen
                        nvd = n0[0] * v[0] + n0[1] * v[1] + n0[2] * v[2]
                        mz = 2 * nvd * n0[2] - v[2]
                        mf_here = mz >= sin_peak
                    else:
                        mf_here = shapes == 1
                    fitted = joint_fit(Ls, ms, vs, K, v, n0, prm, refine, mf_here, js, jc, wk, warm)
                    if shapes == 2:
                        fitted = choose_lobe(Ls, ms, vs, K, v, b, rho, n0, prm, refine, fitted, js, jc, wk, warm,
                                             n1, jc1, js1)
                    if fitted:
                        model = MODEL_MICROFACET if jc[4] > 0.5 else MODEL_LORENTZIAN
                        prev2[0], prev2[1], prev2[2], prev2[3] = prev1[0], prev1[1], prev1[2], prev1[3]
                        # (the neighbours' ps as a Lorentzian's: a start for either form)
                        prev1[0], prev1[1], prev1[2] = n0[0], n0[1], n0[2]
                        prev1[3] = jc[3] / MF_WIDTH if jc[4] > 0.5 else jc[3]
                        col2, col1 = col1, c
                        if jc[2] > 0:
                            # The albedo is the model's diffuse level (the lobe's flank line at w = 0: fs = 1).
                            joint = True
                            b[0], b[1], b[2] = n0[0] * jc[2], n0[1] * jc[2], n0[2] * jc[2]
                            cnt = 0
                            for i in range(ns):
                                sel[i] = js[i] if i < K else False
                                cnt += 1 if sel[i] else 0
                        else:
                            # A metal: the lobe is all its light, no diffuse level is left (c2 <= 0). Its normal
                            # stands; the albedo stays stage 1's level (the lobe's tails), so the quotients and the
                            # lobe below keep their scale.
                            b[0], b[1], b[2] = n0[0] * rho, n0[1] * rho, n0[2] * rho
            rho = math.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
            if not rho > 0.0:
                continue
            nx, ny, nz = b[0] / rho, b[1] / rho, b[2] / rho
            o[C_NORMAL], o[C_NORMAL + 1], o[C_NORMAL + 2] = nx, ny, nz
            o[C_USED] = cnt
            o[C_VALID] = 1.0
            o[C_MODEL] = model
            # RGB albedo from the same subset, and the fit's residual (in units of l.n).
            if joint:
                nv = nx * v[0] + ny * v[1] + nz * v[2]
                mx, my, mz = 2 * nv * nx - v[0], 2 * nv * ny - v[1], 2 * nv * nz - v[2]
                albedo_joint(Ls, Is, ms, sel, ns, nx, ny, nz, mx, my, mz, rho, jc, cnt, o)
            else:
                albedo_lambert(Ls, Is, ms, sel, ns, nx, ny, nz, rho, cnt, o)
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
            o[C_QUOTIENT_MAX] = qmax
            if na > 0:
                o[C_AMBIENT], o[C_AMBIENT + 1] = max(e0 / na, 0.0), max(e1 / na, 0.0)
                o[C_AMBIENT + 2] = max(e2 / na, 0.0)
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
            o[C_SPECULAR_VECTOR], o[C_SPECULAR_VECTOR + 1], o[C_SPECULAR_VECTOR + 2] = sx, sy, sz
            hx, hy, hz = sx + v[0], sy + v[1], sz + v[2]
            hn = math.sqrt(hx * hx + hy * hy + hz * hz)
            hx, hy, hz = hx / hn, hy / hn, hz / hn
            o[C_SPECULAR_NORMAL], o[C_SPECULAR_NORMAL + 1], o[C_SPECULAR_NORMAL + 2] = hx, hy, hz
            o[C_SPECULAR_ANGLE] = math.acos(min(1.0, max(-1.0, hx * nx + hy * ny + hz * nz))) * DEG
            # Step 4: the specular colour: the same weights on what the R, G, B values exceed the diffuse part by.
            swc = c0 = c1 = c2 = 0.0
            a0, a1, a2 = o[C_ALBEDO], o[C_ALBEDO + 1], o[C_ALBEDO + 2]
            for k in range(K):
                swc += wq[k]
                pos = wq[k] > 0         # (an unweighted sample's colour may be NaN: selected, not multiplied)
                ck = L[0, k] * nx + L[1, k] * ny + L[2, k] * nz
                c0 += wq[k] * max(Is[0, k] - a0 * ck, 0.0) if pos else 0.0
                c1 += wq[k] * max(Is[1, k] - a1 * ck, 0.0) if pos else 0.0
                c2 += wq[k] * max(Is[2, k] - a2 * ck, 0.0) if pos else 0.0
            if swc > 0:
                o[C_SPECULAR_COLOUR], o[C_SPECULAR_COLOUR + 1], o[C_SPECULAR_COLOUR + 2] = c0 / swc, c1 / swc, c2 / swc
            # Step 5: the lobe, fitted to the quotients against the angle from the axis.
            if axis_mirror:
                ax, ay, az = mx, my, mz
            else:
                ax, ay, az = sx, sy, sz
            o[C_LOBE_AXIS], o[C_LOBE_AXIS + 1], o[C_LOBE_AXIS + 2] = ax, ay, az
            wall = aw[0]          # (free after step 1) every lamp's angle, in a loop that vectorises, then packed
            for k in range(K):
                wall[k] = acos_deg(L[0, k] * ax + L[1, k] * ay + L[2, k] * az)
            nl = 0
            for k in range(K):
                # (packed without a branch; q is NaN or finite, and NaN >= x is false)
                lw[nl] = wall[k]
                lq[nl] = q[k]
                nl += 1 if vs[k] & (q[k] >= lobe_min_q) else 0
            if joint and axis_mirror and nl >= 4 and jc[4] < 0.5:
                # The joint fit already fitted this lobe about this axis, to the same samples (in intensity, i.e.
                # quotients weighted by (rho l.n)^2): report it rather than fit it again; fs = 1 by its albedo.
                pa, fa, ps = jc[0] / jc[2], jc[1] / (90.0 * jc[2]), jc[3]
                se = 0.0
                for i in range(nl):
                    t = lw[i] / ps
                    e = lq[i] - (pa / (1.0 + t * t) + fa * lw[i] + 1.0)
                    se += e * e
                o[C_PA], o[C_PS], o[C_FA], o[C_FS], o[C_LOBE_RMS] = pa, ps, fa, 1.0, math.sqrt(se / nl)
            elif fit_lobe(lw, lq, nl, prm[I_PS_MIN], prm[I_PS_MAX], res, bt, mo):
                o[C_PA], o[C_PS], o[C_FA], o[C_FS], o[C_LOBE_RMS] = res[0], res[1], res[2], res[3], res[4]
            else:
                o[C_PA], o[C_PS], o[C_FA], o[C_FS], o[C_LOBE_RMS] = np.nan, np.nan, np.nan, np.nan, np.nan
            if want_v:
                visibility_levels(q, vs, wall, K, o[C_PA], o[C_PS], o[C_FA], o[C_FS], wq, vis[ro, c])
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
                out[plane * CH_LO[j] + p * CH_N[j] + (j - CH_LO[j])] = orow[c, j]


@njit(cache=True, fastmath=FAST, error_model="numpy")
def visibility_levels(q, vs, w, K, pa, ps, fa, fs, ratio, dest):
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


@dataclass(frozen=True)
class FitSetup:
    """What every strip of one fit shares."""
    G: np.ndarray          # (10,) float64 geometry vector (geometry.LightGeometry.vector)
    lamps: np.ndarray      # (K, 3) float64 lamp positions in mm (near light) or unit directions (far light)
    gain: np.ndarray       # (K, 3) float64 per-lamp, per-channel intensity factors divided out of every sample
    wmono: np.ndarray      # (3,) float64 weights of R, G, B in the monochrome value
    prm: np.ndarray        # float64 parameter vector (params.FitParams.vector, indices params.P)
    pscale: np.ndarray     # (K,) float64: image k's linear value is its stored value times pscale[k]
    psat: np.ndarray       # (K,) float64: image k's samples are clipped from this linear value
    beam: np.ndarray       # (K, rows, cols) float64 each lamp's beam falloff over the image's cells (divided out,
                           # bilinear between cell centres), or (0, 1, 1): none
    height: int            # the image's height (the cells' rows span it)


@dataclass(frozen=True)
class Strip:
    """One strip of the stack: output rows [first, first + nout) of pix (image rows row0 + first ...)."""
    pix: np.ndarray        # (K, R, W, 3) float32 linear, or uint16 (times pscale): the strip plus any pooling halo
    row0: int              # image row of pix's first row
    first: int             # pix's first output row
    nout: int              # output rows
    mask: np.ndarray       # (nout, W) uint8: fit where nonzero
    points: np.ndarray     # (nout, W, 3) surface points in mm when G[0] = 2 (the camera model's rays), else empty


@dataclass(frozen=True)
class StripMaps:
    """Where the kernel writes one strip's results (every element of each: none needs zeroing)."""
    out: np.ndarray        # (nout * W * NCH,) float32, channel-group planar (layout.group_views)
    hist: np.ndarray       # (nout, histogram_bins) int64 per-row quotient histogram
    quotients: np.ndarray  # (nout, W, K) float32 per-lamp quotients, or an empty (0, 0, 0) array
    visibility: np.ndarray  # (nout, W, ceil(K / VIS_PER_BYTE)) uint8 packed levels, or an empty (0, 0, 0) array


def fit_strip(strip: Strip, setup: FitSetup, maps: StripMaps):
    """Fit one strip (fit_strip_kernel) into `maps`."""
    fit_strip_kernel(strip.pix, setup.pscale, setup.psat, strip.row0, strip.first, strip.nout, setup.G, strip.points,
                     setup.lamps, setup.gain, setup.wmono, setup.prm, strip.mask, maps.out, maps.hist,
                     maps.quotients, maps.visibility, setup.beam, setup.height)
