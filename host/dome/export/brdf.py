"""The project's physical model for the web: the maps OpenLIME's BRDF layer takes (src/LayerBRDF.js, ShaderBRDF.js),
and our own lobe packed for a shader of ours, from a fit folder, strip by strip.

OpenLIME renders (kd / pi + ks * ward(alpha)) * (n.l), gamma 2.2, with V = (0, 0, 1), an isotropic Ward lobe
exp(-tan^2(delta) / alpha^2) / (4 pi alpha^2 sqrt((l.n)(n.v))) of the half vector's angle delta from the normal,
and alpha = (1 - gloss * (maxG - minG) - minG)^4 from the gloss map, minG = 1 - alphaMax^(1/4),
maxG = 1 - alphaMin^(1/4) (its alphaLimits, default 0.01 and 0.5). Our fit's model is
I = (l.n) (A + (f(w) - 1) S'),  f(w) = pa / (1 + (w / ps)^2) + fa w + fs  (fit/relight.py). The maps:
- kd = A, the albedo (so OpenLIME's image is ours over pi, everywhere alike);
- the Ward lobe nearest the Lorentzian in least squares over w = 0-80 degrees weighted by the solid angle (with
  V = (0, 0, 1), delta = w / 2 at the mirror direction): ks exp(-tan^2(w/2) / alpha^2) / (4 alpha^2) against
  pa S' / (1 + (w / ps)^2); for each ps the best alpha (within alphaLimits) and gain, tabulated once (ward_match).
  A Ward lobe falls faster than a Lorentzian: the match leaves 3-10 % of the lobe's energy. The flank (fa, fs) is
  not in OpenLIME's model;
- normals (n + 1) / 2, and (0.5, 0.5, 0.5) where nothing was fitted (OpenLIME's "no normal").
kd and ks are stored sRGB-encoded (colorspaces "srgb"), gloss and the normals as they are. Our own lobe:
lobe.png, RGBA = pa, ps, fa, fs, each t = byte / 255 * (max - min) + min, the value t (fa, fs) or 10^t - 1 (pa)
or 10^t (ps), the ranges in brdf.json (the 0.1 and 99.9 percentiles of the fitted pixels: values beyond are
clipped)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from .. import stack as st
from ..atomic import atomic_write_bytes
from ..colour import REC709_LUMA
from ..fit.kernels.relighting import SPECULAR_COLOUR_MIN
from .images import Image, StripImages
from .sources import FitMaps

ALPHA_LIMITS = (0.01, 0.5)          # OpenLIME's default alphaLimits, which the gloss map is scaled for
_MAPS = ("normals", "albedo", "specular_colour", "pa", "ps", "fa", "fs", "valid")
LOBE = ("pa", "ps", "fa", "fs")
LOBE_ENCODING = ("log10(1 + pa)", "log10(ps)", "fa", "fs")
SAMPLE_STEP = 61                    # every 61st fitted pixel sampled for the lobe's ranges (61: no grid aliasing)


def _lobe_values(m: dict[str, np.ndarray], mask: np.ndarray) -> np.ndarray:
    """(n, 4) the encoded lobe parameters (LOBE_ENCODING) of the pixels in mask."""
    return np.stack([np.log10(1 + np.maximum(m["pa"][..., 0][mask], 0)),
                     np.log10(np.maximum(m["ps"][..., 0][mask], 1e-3)),
                     m["fa"][..., 0][mask], m["fs"][..., 0][mask]], axis=-1)


def _ward_table(n_ps: int = 64, n_alpha: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(log ps, alpha, gain) of the least-squares Ward match of a unit Lorentzian of width ps (degrees)."""
    w = np.radians(np.linspace(0, 80, 161))
    weight = np.sin(w) + 0.02                  # (solid angle; a little weight at the peak itself)
    alphas = np.exp(np.linspace(math.log(ALPHA_LIMITS[0]), math.log(ALPHA_LIMITS[1]), n_alpha))
    e = np.exp(-np.tan(w / 2)[None] ** 2 / alphas[:, None] ** 2)                     # (alpha, w)
    log_ps = np.linspace(math.log(0.1), math.log(90), n_ps)
    best_alpha, best_gain = np.empty(n_ps), np.empty(n_ps)
    for i, lp in enumerate(log_ps):
        t = 1 / (1 + (np.degrees(w) / math.exp(lp)) ** 2)
        c = (weight * t * e).sum(axis=1) / np.maximum((weight * e * e).sum(axis=1), 1e-30)
        j = int(np.argmin((weight * (t - c[:, None] * e) ** 2).sum(axis=1)))
        best_alpha[i], best_gain[i] = alphas[j], c[j] * 4 * alphas[j] ** 2
    return log_ps, best_alpha, best_gain


_WARD = _ward_table()


def ward_match(ps_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(alpha, gain): the Ward lobe ks = gain * pa * S' with roughness alpha nearest a Lorentzian of width ps."""
    lp = np.log(np.clip(ps_deg, 0.1, 90))
    return np.interp(lp, _WARD[0], _WARD[1]), np.interp(lp, _WARD[0], _WARD[2])


def gloss_from_alpha(alpha: np.ndarray, limits=ALPHA_LIMITS) -> np.ndarray:
    """OpenLIME's gloss (0-1) for a Ward alpha: the inverse of ShaderBRDF's alpha(gloss)."""
    min_g, max_g = 1 - limits[1] ** 0.25, 1 - limits[0] ** 0.25
    return np.clip((1 - min_g - np.clip(alpha, *limits) ** 0.25) / (max_g - min_g), 0, 1)


def excess_colour(albedo: np.ndarray, spec: np.ndarray) -> np.ndarray:
    """S' (.., 3): the colour the lobe's excess is painted in, as the relighting kernel takes it (its
    excess_colour): the specular colour scaled to the albedo's luminance, or the albedo where none was measured."""
    w = np.asarray(REC709_LUMA, dtype=np.float32)
    am, sm = albedo @ w, spec @ w
    measured = sm > SPECULAR_COLOUR_MIN * am
    k = np.where(measured & (sm > 1e-9), am / np.where(sm > 1e-9, sm, 1), 0)[..., None]
    return np.where(measured[..., None], spec * k, albedo)


def write_brdf(fit: Path, out: Path, *, quality: int = 95, tiles: bool = False, progress=None) -> Path:
    """`out`/kd.jpg, ks.jpg, normals.jpg, gloss.jpg (OpenLIME's BRDF layer), lobe.png (ours) and brdf.json."""
    fit, out = Path(fit), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = FitMaps(fit, _MAPS)
    try:
        W, H = rows.width, rows.height
        samples = []
        for _, _, m in rows.strips():                 # (first pass: the lobe parameters' ranges)
            ok = (m["valid"][..., 0] > 0) & (m["ps"][..., 0] > 0)
            samples.append(_lobe_values(m, ok)[::SAMPLE_STEP])
        samples = np.concatenate(samples)
        lo, hi = (np.percentile(samples, [0.1, 99.9], axis=0) if len(samples) else (np.zeros(4), np.ones(4)))
        span = np.maximum(hi - lo, 1e-9)
        jpeg = {"Compression": f"jpeg:{quality}", "jpeg:subsampling": "4:4:4"}
        files = {"kd": Image("kd.jpg", 3, jpeg), "ks": Image("ks.jpg", 3, jpeg),
                 "normals": Image("normals.jpg", 3, jpeg), "gloss": Image("gloss.jpg", 1, jpeg),
                 "lobe": Image("lobe.png", 4, tiles=False)}
        with StripImages(out, files, W, H, tiles) as images:
            for y0, y1, m in rows.strips():
                images.write(_brdf_rows(m, lo, span))
                if progress:
                    progress(y1, H)
    finally:
        rows.close()
    manifest = {
        "schema": "dome-brdf/1", "width": W, "height": H,
        "openlime": {"type": "brdf", "channels": {k: files[k].file for k in ("kd", "ks", "normals", "gloss")},
                     "colorspaces": {"kd": "srgb", "ks": "srgb"}, "alphaLimits": list(ALPHA_LIMITS)},
        "relit_scale": "OpenLIME's image is the fit's divided by pi (kd is the albedo)",
        "lobe": {"file": "lobe.png", "channels": list(LOBE), "encoding": list(LOBE_ENCODING), "min": lo.tolist(),
                 "max": hi.tolist(),
                 "model": "I = (l.n) (A + (f(w) - 1) S'), f(w) = pa / (1 + (w/ps)^2) + fa w + fs, w in degrees "
                          "from the normal's mirror direction; encoded = byte / 255 * (max - min) + min"}}
    atomic_write_bytes(out / "brdf.json", (json.dumps(manifest, indent=1) + "\n").encode())
    return out


def _brdf_rows(m: dict[str, np.ndarray], lo: np.ndarray, span: np.ndarray) -> dict[str, np.ndarray]:
    """One strip's kd, ks, normals, gloss and lobe images, values in [0, 1] as they are to be stored."""
    valid = m["valid"][..., :1] > 0
    has_lobe = valid & (m["ps"] > 0)
    alpha, gain = ward_match(np.where(has_lobe, m["ps"], 1.0))
    ks = np.where(has_lobe, gain * np.maximum(m["pa"], 0) * excess_colour(m["albedo"], m["specular_colour"]), 0)
    lobe = (_lobe_values(m, np.ones(valid.shape[:2], bool)).reshape(*valid.shape[:2], 4) - lo) / span
    return {"kd": st.linear_to_srgb(np.clip(np.where(valid, m["albedo"], 0), 0, 1)),
            "ks": st.linear_to_srgb(np.clip(ks, 0, 1)),
            "normals": np.where(valid, np.clip((m["normals"] + 1) / 2, 0, 1), 0.5),
            "gloss": np.where(has_lobe, gloss_from_alpha(alpha), 0),
            "lobe": np.where(has_lobe, np.clip(lobe, 0, 1), 0)}
