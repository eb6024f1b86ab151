"""A lamp check without spheres: from a fit's normals, albedo and lobe, each lamp's 3-D position re-estimated from its
own frame over the object's lit pixels (near light: every pixel sees the lamp from its own point, so the pixels
across the field together fix the position), compared with the position the fit used (the calibration in force). A
lamp knocked since its calibration shows as a position off by more than the tolerance.

Model, per pixel p of lamp k at X: I_p = s * rho_p * max(n_p . u, 0) * (d_ref / |X - p|)^2 * f_p(w), u = (X - p) /
|X - p|, with s the lamp's scale (its output: free), rho_p, n_p the fit's monochrome albedo and normal, f_p on a
glossy pixel the fit's lobe in quotient units (pa / (1 + (w/ps)^2) + fa w + fs, w the angle of u from the pixel's
lobe axis: the model the fit's quotients follow, so its gloss is predicted rather than read as a moved lamp) and 1
on a matte one, I_p the frame's monochrome value with the lamp's gain and beam divided out. Samples lit from near
the mirror direction (the lobe's peak, where one lobe fits least well) or clipped are left out. X moves across the
line from the dome's centre (along it a frame tells little: further away is only dimmer) from the calibrated
position; X and s by robust least squares (soft L1, so cast shadows weigh little); the uncertainty from the
Jacobian."""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import stack as st
from ..colour import REC709_LUMA
from .pipeline import lamp_beams, lamp_gains, read_map, subset

TOLERANCE_MM = 3.0       # a lamp further than this from its calibrated position is flagged ...
SIGMAS = 3.0             # ... when that is also this many times its uncertainty
SAMPLES = 3000           # pixels used per lamp (chosen once, spread over the object)
SPECULAR_CONE_DEG = 40.0  # samples lit from within this of the mirror direction are left out (the lobe's peak)
GLOSSY_QUOTIENT = 1.5     # a pixel some lamp lit this many times over the diffuse model is glossy: left out of the
                          # Lambertian reading, read with the fit's lobe in the other (a matte pixel's lobe is noise)
NEUTRAL_LOBE = (0.0, 1.0, 0.0, 1.0)    # pa, ps, fa, fs of no lobe: f(w) = 1
SPREAD = 7.0             # a lamp is flagged only beyond the session's own spread too: the lamps' median offset plus
                         # this many robust sigmas (MAD), so an object the check reads less well (whose unmoved lamps
                         # read several mm off) raises its own bar instead of naming lamps that did not move


@dataclass
class LampCheck:
    """One lamp's check: its position as the fit used it, as its frame shows it, how far apart, how sure."""

    lamp: int
    calibrated_mm: list
    estimated_mm: list
    offset_mm: float
    sigma_mm: float          # the estimate's standard uncertainty along the offset's direction
    pixels: int
    flagged: bool
    bar_mm: float = TOLERANCE_MM    # the offset it had to pass to be flagged (the tolerance, or the session's spread)
    reading: str = "lambert"        # how the frames were read: "lambert" (the matte pixels) or "lobe" (every pixel,
                                    # the glossy ones with the fit's lobe)

    def message(self) -> str:
        return (f"lamp {self.lamp} looks {self.offset_mm:.1f} ± {self.sigma_mm:.1f} mm from its calibrated "
                f"position: re-calibrate with `dome calibrate --lamps {self.lamp}`")

    def as_dict(self) -> dict:
        return {"lamp": self.lamp, "calibrated_mm": [round(v, 3) for v in self.calibrated_mm],
                "estimated_mm": [round(v, 3) for v in self.estimated_mm], "offset_mm": round(self.offset_mm, 3),
                "sigma_mm": round(self.sigma_mm, 3), "pixels": self.pixels, "flagged": self.flagged,
                "bar_mm": round(self.bar_mm, 3), "reading": self.reading}


@dataclass
class Pixels:
    """The fitted pixels the check reads, N of them: where they are and what the fit found there."""

    rows: np.ndarray       # (N,) image rows
    cols: np.ndarray       # (N,) image columns
    normals: np.ndarray    # (N, 3) unit normals
    albedo: np.ndarray     # (N,) monochrome albedo
    lobe: np.ndarray       # (N, 4) pa, ps, fa, fs of the fit's lobe (quotient units; a matte pixel: NEUTRAL_LOBE)
    axis: np.ndarray       # (N, 3) the lobe's axis (w is measured from it)
    glossy: np.ndarray     # (N,) bool: some lamp lit it GLOSSY_QUOTIENT times over the diffuse model

    def take(self, keep: np.ndarray, with_lobe: bool = True) -> "Pixels":
        """The pixels `keep` (bool (N,) or indices), with their lobes or, with_lobe=False, none."""
        lobe = self.lobe[keep] if with_lobe else np.tile(NEUTRAL_LOBE, (len(self.rows[keep]), 1))
        return Pixels(self.rows[keep], self.cols[keep], self.normals[keep], self.albedo[keep], lobe, self.axis[keep],
                      self.glossy[keep])


@dataclass
class Samples:
    """The pixels both readings use, and which of them each one takes."""

    pixels: Pixels
    matte: np.ndarray      # indices into pixels: up to SAMPLES of the matte ones (the Lambertian reading)
    every: np.ndarray      # indices into pixels: up to SAMPLES of all (the reading with the lobes), or none when no
                           # pixel is glossy


def _pick(idx: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Up to n of the indices idx, taken evenly at random (all of them when there are no more)."""
    return idx if len(idx) <= n else idx[np.random.default_rng(seed).choice(len(idx), n, replace=False)]


def _pixels(fit_dir: Path, samples: int) -> Samples:
    """The fitted pixels to use: valid, lit enough to be read, facing the camera; for each reading up to `samples` of
    them at random."""
    valid = read_map(fit_dir, "valid.png")[..., 0] > 0.5
    normals = read_map(fit_dir, "normals.exr")
    albedo = read_map(fit_dir, "albedo.exr") @ np.asarray(REC709_LUMA, dtype=np.float32)
    ok = valid & (albedo > 0.02 * max(float(np.percentile(albedo[valid], 95)), 1e-6)) & (normals[..., 2] > 0.2)
    rows, cols = np.nonzero(ok)
    glossy = read_map(fit_dir, "quotient_max.exr")[rows, cols, 0] >= GLOSSY_QUOTIENT
    matte = _pick(np.flatnonzero(~glossy), samples, 0)
    every = _pick(np.arange(len(rows)), samples, 1) if glossy.any() else np.zeros(0, dtype=np.int64)
    union = np.union1d(matte, every)
    rows, cols, glossy = rows[union], cols[union], glossy[union]
    lobe = np.stack([read_map(fit_dir, f)[rows, cols, 0] for f in ("pa.exr", "ps.exr", "fa.exr", "fs.exr")],
                    axis=1).astype(np.float64)
    lobe[~(glossy & np.isfinite(lobe).all(axis=1) & (lobe[:, 1] > 0))] = NEUTRAL_LOBE
    px = Pixels(rows, cols, normals[rows, cols].astype(np.float64), albedo[rows, cols].astype(np.float64), lobe,
                read_map(fit_dir, "lobe_axis.exr")[rows, cols].astype(np.float64), glossy)
    return Samples(px, np.searchsorted(union, matte), np.searchsorted(union, every))


def _lobe(px: Pixels, cos_w: np.ndarray) -> np.ndarray:
    """(..., N) the fit's lobe f(w) at each pixel for light at cos_w (..., N) from the pixel's lobe axis; below 0.05
    (a lobe fitted far off at this angle) the diffuse level, 1, as the visibility levels take it."""
    w = np.degrees(np.arccos(np.clip(cos_w, -1.0, 1.0)))
    pa, ps, fa, fs = px.lobe.T
    f = pa / (1.0 + (w / ps) ** 2) + fa * w + fs
    return np.where(f > 0.05, f, 1.0)


def check_lamps(fit_dir: Path, stack: st.Stack | None = None, *, tolerance_mm: float = TOLERANCE_MM,
                samples: int = SAMPLES) -> list[LampCheck]:
    """Each lamp of a near-light fit in `fit_dir` (fit.json: its stack, geometry) checked against its frame; [] for
    a far-light fit (no positions to check). The object's height above the plane the fit assumed is unknown and
    shifts every lamp alike: it is taken as the height at which the lamps' median offset is least (most lamps have
    not moved). Two readings: the matte pixels by Lambert's law, and every pixel with the glossy ones' lobes; the
    one whose unmoved lamps agree better (the smaller spread of the lamps' offsets) is kept — the lobe is the fit's
    Lorentzian, which predicts a gloss of that shape and misleads on another (a GGX or brushed metal)."""
    import json

    from .geometry import light_geometry

    fit_dir = Path(fit_dir)
    meta = json.loads((fit_dir / "fit.json").read_text())
    if not meta["geometry"]["near"]:
        return []
    stack = _subset(stack or st.open_stack(meta["stack"]), meta["lamps"])
    geom = light_geometry(stack, meta["geometry"]["surface_height_mm"])
    picked = _pixels(fit_dir, samples)
    px = picked.pixels
    if max(len(picked.matte), len(picked.every)) < 50:
        return []
    gains, beams = lamp_gains(stack), lamp_beams(stack)
    luma = np.asarray(REC709_LUMA)
    shape = stack.shape()
    meas = np.empty((len(stack.images), len(px.rows)))   # per lamp: monochrome values, gain and beam divided out
    clipped = np.empty(meas.shape, dtype=bool)
    for i in range(len(stack.images)):
        img = stack.read(i)[px.rows, px.cols]
        meas[i] = (img / gains[i]) @ luma
        if beams.shape[0]:
            meas[i] /= _beam_at(beams[i], px.rows, px.cols, shape)
        clipped[i] = (img >= 0.98).any(axis=1)
    lamps = np.array([im.lamp for im in stack.images])
    X0 = np.asarray(geom.lamps, dtype=np.float64)
    dref = float(meta["geometry"]["reference_mm"])
    base = geom.surface_height_mm
    camera_o = np.asarray(geom.camera["position_mm"], dtype=np.float64)

    def read_with(keep: np.ndarray, with_lobe: bool, name: str) -> list[LampCheck]:
        use = px.take(keep, with_lobe)
        meas_k, clipped_k = meas[:, keep], clipped[:, keep]

        def at(z, every=1):
            pts = light_geometry(stack, z).points_at(use.rows, use.cols)
            return _fit_lamps(lamps[::every].tolist(), X0[::every], pts, use, meas_k[::every], clipped_k[::every],
                              dref, tolerance_mm, camera_o, name)

        tried = {}

        def median_offset(z):       # (the height is searched with every fourth lamp: it shifts them all alike)
            if z not in tried:      # (the fine search's middle is the coarse one's best)
                tried[z] = float(np.median([c.offset_mm for c in at(z, every=4)]))
            return tried[z]

        coarse = min(np.arange(base, base + 10.5, 1.0), key=median_offset)
        best = min(np.arange(coarse - 0.75, coarse + 0.8, 0.25), key=median_offset)
        return held_to_spread(at(best), tolerance_mm)

    readings = [read_with(keep, lobe, name) for keep, lobe, name in ((picked.matte, False, "lambert"),
                                                                      (picked.every, True, "lobe")) if len(keep) >= 50]
    spreads = [_spread(checks) for checks in readings]
    return min(zip(readings, spreads), key=lambda r: np.inf if r[1] is None else r[1])[0] if readings else []


def _spread(checks: list[LampCheck]) -> float | None:
    """The lamps' median offset plus SPREAD robust sigmas (MAD), or None for fewer than 8 lamps with an estimate."""
    offsets = np.array([c.offset_mm for c in checks if np.isfinite(c.sigma_mm)])
    if len(offsets) < 8:
        return None
    med = float(np.median(offsets))
    return med + SPREAD * 1.4826 * float(np.median(np.abs(offsets - med)))


def held_to_spread(checks: list[LampCheck], tolerance_mm: float = TOLERANCE_MM) -> list[LampCheck]:
    """Flag a lamp only over the larger of the tolerance and the session's own spread (SPREAD)."""
    import dataclasses

    spread = _spread(checks)
    if spread is None:
        return checks
    bar = max(tolerance_mm, spread)
    return [dataclasses.replace(c, bar_mm=bar, flagged=c.flagged and c.offset_mm > bar) for c in checks]


def _fit_lamps(lamps: list[int], X0: np.ndarray, pts: np.ndarray, px: Pixels, meas: np.ndarray,
               clipped: np.ndarray, dref: float, tolerance_mm: float, camera_o: np.ndarray,
               reading: str) -> list[LampCheck]:
    """L lamps at once: each one's tangential offset from its X0 (L, 3) and its scale, by robust least squares over
    its unclipped samples of the pixels px at points pts (N, 3), measured meas (L, N), clipped (L, N).

    The loss is soft L1 (scale 5 % of the lamp's median sample), minimised by damped Gauss-Newton (Levenberg-
    Marquardt) with every lamp in the same array operations, the parameters scaled as 10 mm, 10 mm and the starting
    scale; the offsets' derivatives by forward differences."""
    L = len(lamps)
    t1, t2 = (np.array(v) for v in zip(*(_tangents(x) for x in X0)))          # (L, 3) each
    n, alb = px.normals, px.albedo
    # Samples outside the lobe's peak only (the light over SPECULAR_CONE_DEG from the view's mirror direction).
    to_c = X0.T[:, :, None] - pts.T[:, None, :]                                # (3, L, N) to the lamp, components
    view = camera_o - pts
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    mirror = (2 * np.einsum("ij,ij->i", n, view)[:, None] * n - view).T[:, None, :]
    off_peak = (mirror[0] * to_c[0] + mirror[1] * to_c[1] + mirror[2] * to_c[2]
                < np.cos(np.radians(SPECULAR_CONE_DEG)) * np.sqrt(to_c[0] ** 2 + to_c[1] ** 2 + to_c[2] ** 2))
    keep = ~clipped & off_peak                                                   # (L, N)
    counts = keep.sum(axis=1)
    n_c, axis_c = n.T[:, None, :], px.axis.T[:, None, :]                         # (3, 1, N)

    def model(x, idx, da=0.0, db=0.0):   # (l, N) the light the fit's model predicts for the lamps idx at scale 1,
        t = (x[:, 0] + da)[:, None] * t1[idx] + (x[:, 1] + db)[:, None] * t2[idx]      # offsets x[:, :2] (+da, db)
        d = to_c[:, idx] + t.T[:, :, None]
        r2 = d[0] ** 2 + d[1] ** 2 + d[2] ** 2
        r = np.sqrt(r2)
        cos_n = (n_c[0] * d[0] + n_c[1] * d[1] + n_c[2] * d[2]) / r
        cos_w = (axis_c[0] * d[0] + axis_c[1] * d[1] + axis_c[2] * d[2]) / r
        return alb * np.maximum(cos_n, 0.0) * (dref * dref / r2) * _lobe(px, cos_w)

    every = np.arange(L)
    m0 = model(np.zeros((L, 3)), every)
    lit = keep & (m0 > 0)
    with warnings.catch_warnings():                     # (a lamp none of its samples see: no median, NaN)
        warnings.simplefilter("ignore", RuntimeWarning)
        s0 = np.nanmedian(np.where(lit, meas / np.where(m0 > 0, m0, 1.0), np.nan), axis=1)
        fscale = 0.05 * (np.nanmedian(np.where(keep, np.abs(meas), np.nan), axis=1) + 1e-9)
    s0 = np.where(np.isfinite(s0), s0, 1.0)
    fscale = np.where(np.isfinite(fscale), fscale, 1.0)[:, None]
    D = np.stack([np.full(L, 10.0), np.full(L, 10.0), np.abs(s0) + 1e-9], axis=1)   # parameter scales
    H = 1e-3                                                                    # mm, the offsets' difference step

    def evaluate(x, idx):            # for the lamps idx: residuals (l, N), Jacobian (l, N, 3), robust cost (l,)
        m = model(x, idx)
        J = np.stack([x[:, 2:3] * (model(x, idx, da=H) - m) / H, x[:, 2:3] * (model(x, idx, db=H) - m) / H, m],
                     axis=2)
        r = np.where(keep[idx], x[:, 2:3] * m - meas[idx], 0.0)
        cost = np.sum(2 * fscale[idx] ** 2 * (np.sqrt(1 + (r / fscale[idx]) ** 2) - 1), axis=1)
        return r, J, cost

    x = np.stack([np.zeros(L), np.zeros(L), s0], axis=1)
    r, J, cost = evaluate(x, every)
    lam = np.full(L, 1e-3)
    active = counts >= 30
    for _ in range(60):
        idx = np.flatnonzero(active)
        if not len(idx):
            break
        # Gauss-Newton on the robust cost: the gradient weighs each residual by rho' = (1 + z)^-1/2, the Hessian by
        # rho' + 2 z rho'' = (1 + z)^-3/2 (z the squared residual over the loss's scale), as scipy's trust region does.
        z = 1 + (r[idx] / fscale[idx]) ** 2
        Js = J[idx] * D[idx, None, :]
        A = np.matmul(Js.transpose(0, 2, 1) * (keep[idx] * z ** -1.5)[:, None, :], Js)
        g = np.matmul(Js.transpose(0, 2, 1), (keep[idx] * z ** -0.5 * r[idx])[..., None])[..., 0]
        diag = np.diagonal(A, axis1=1, axis2=2) + 1e-12          # (a lamp its samples do not constrain stays put)
        A_damped = A + lam[idx, None, None] * np.eye(3) * diag[:, None, :]
        step = -np.linalg.solve(A_damped, g[..., None])[..., 0] * D[idx]
        r_new, J_new, cost_new = evaluate(x[idx] + step, idx)
        better = cost_new < cost[idx]
        converged = better & ((cost[idx] - cost_new <= 1e-8 * cost[idx]) |           # scipy's ftol and xtol
                              (np.linalg.norm(step, axis=1) <= 1e-8 * (np.linalg.norm(x[idx], axis=1) + 1e-8)))
        up = idx[better]
        x[up], r[up], J[up], cost[up] = x[up] + step[better], r_new[better], J_new[better], cost_new[better]
        lam[idx] = np.where(better, lam[idx] / 3, lam[idx] * 4)
        active[idx] = ~(converged | (lam[idx] > 1e10))
    out = []
    for i, lamp in enumerate(lamps):
        if not counts[i] >= 30:
            out.append(LampCheck(lamp, X0[i].tolist(), X0[i].tolist(), 0.0, float("inf"), int(counts[i]), False,
                                 reading=reading))
            continue
        k = keep[i]
        a, b = x[i, :2]
        X = X0[i] + a * t1[i] + b * t2[i]
        dist = float(np.hypot(a, b))
        # Uncertainty: Gauss-Newton covariance of the robust cost, scaled by the robust residual level.
        Jr = J[i, k, :2] * ((1 + (r[i, k] / fscale[i]) ** 2) ** -0.75)[:, None]
        sig2 = float(np.median(r[i, k] ** 2) / 0.455)               # (median of chi2(1) is 0.455)
        try:
            cov = np.linalg.inv(Jr.T @ Jr) * sig2
        except np.linalg.LinAlgError:
            cov = np.eye(2) * 1e6
        u = x[i, :2] / dist if dist > 1e-9 else np.array([1.0, 0.0])
        sigma = float(np.sqrt(max(u @ cov @ u, 0.0)))
        out.append(LampCheck(lamp, X0[i].tolist(), X.tolist(), dist, sigma, int(counts[i]),
                             dist > tolerance_mm and dist > SIGMAS * sigma, reading=reading))
    return out


def _tangents(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors across the line from the dome's centre to x: the lamp moves along them when knocked on its
    mount (along the line itself a frame tells little: a lamp further away is only a dimmer one)."""
    u = x / np.linalg.norm(x)
    t1 = np.cross(u, [0.0, 0.0, 1.0])
    t1 = t1 / np.linalg.norm(t1) if np.linalg.norm(t1) > 1e-6 else np.array([1.0, 0.0, 0.0])
    return t1, np.cross(u, t1)


def _beam_at(grid: np.ndarray, rows, cols, shape) -> np.ndarray:
    """The beam grid (GR, GC) at pixels (rows, cols) of an image of `shape`, bilinear between cell centres."""
    from scipy.ndimage import map_coordinates

    gr, gc = grid.shape
    y = np.clip((rows + 0.5) * gr / shape[0] - 0.5, 0, gr - 1)
    x = np.clip((cols + 0.5) * gc / shape[1] - 0.5, 0, gc - 1)
    return map_coordinates(grid, [y, x], order=1, mode="nearest")


def _subset(stack: st.Stack, lamps: list[int]) -> st.Stack:
    """The stack's images of `lamps` (those the fit used)."""
    return subset(stack, [k for k in stack.lamp_indices if k not in lamps])


def write_check(fit_dir: Path, checks: list[LampCheck]) -> Path:
    """FIT/lampcheck.json: every lamp's check and the flagged ones' messages."""
    from ..atomic import atomic_write_json

    path = Path(fit_dir) / "lampcheck.json"
    bar = max((c.bar_mm for c in checks), default=TOLERANCE_MM)
    note = (f"on this object unmoved lamps read up to about {bar:.1f} mm (its gloss or relief): only a lamp moved "
            f"further than that is named here; check lamps on a session of a matte object"
            if bar > TOLERANCE_MM + 0.5 else "")
    atomic_write_json(path, {"tolerance_mm": TOLERANCE_MM, "bar_mm": round(bar, 3), "note": note,
                             "lamps": [c.as_dict() for c in checks],
                             "flagged": [c.message() for c in checks if c.flagged]})
    return path


@dataclass
class Findings:
    """What the check after a fit found: the lamps it names, or why it could not run."""

    moved: list = field(default_factory=list)      # LampCheck of each flagged lamp
    error: str = ""

    @property
    def lamps(self) -> list[int]:
        return [c.lamp for c in self.moved]

    def messages(self) -> list[str]:
        return [c.message() for c in self.moved] + ([f"the lamp check could not run: {self.error}"]
                                                     if self.error else [])


def check_and_write(fit_dir: Path) -> Findings:
    """The check after a fit: FIT/lampcheck.json, and what it found (nothing for a far-light fit). It is advice on
    top of a finished fit, so it never fails it: a check that cannot run says why."""
    try:
        checks = check_lamps(fit_dir)
    except Exception as exc:
        return Findings(error=str(exc))
    if checks:
        write_check(fit_dir, checks)
    return Findings(moved=[c for c in checks if c.flagged])
