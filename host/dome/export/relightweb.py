"""relight's web format (what relight-cli builds and OpenLIME and the relight viewer open): `info.json` and
`plane_N.jpg`, here for the project's own RTI fits (rtifit.py: an LRGB PTM or an RGB HSH), with `normals.jpg` from
the fit when there is one, and optionally a Deep Zoom pyramid of every image (dzi.py: `plane_N.dzi`).

The layout (relight's src/rti.cpp and src/material.h): each plane value v in [0, 1] (the byte / 255) stands for the
coefficient (v - bias) * scale, one scale and bias per plane in info.json's `materials`, three planes to a JPEG.
- type "ptm", colorspace "lrgb", nine planes: plane_0 the colour (r, g, b: scale 1, bias 0), plane_1 the luminance
  terms (1, x, y), plane_2 (x^2, xy, y^2), with x, y the light direction's lx, ly; relit = L * rgb.
- type "hsh", colorspace "rgb", 27 planes: plane_j the j-th HSH term of r, g and b; relit channel c = the terms'
  weighted sum of planes c, c + 3, ...
The JPEGs are top row first, as images are.

relight writes its planes as JPEGs in the RGB colour space; OpenImageIO writes YCbCr, whose transform mixes the
three coefficients of a plane and whose default 4:2:0 subsampling halves two of them: so the planes are written
4:4:4 at quality 98, which holds the relit image within about 41 dB of the fit (relight's own: 42)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_bytes
from .images import Image, StripImages
from .rtifit import RtiFit
from .sources import FitMaps

# The spool's PTM terms are a0..a5 = u^2, v^2, uv, u, v, 1 (rtifit.ptm_weights); relight's lrgb planes after the
# colour hold 1, x, y, x^2, xy, y^2.
RELIGHT_PTM_ORDER = (5, 3, 4, 0, 2, 1)


def plane_channels(fit: RtiFit) -> list[int]:
    """The spool's channel behind each of relight's planes, in plane order."""
    if fit.basis.colorspace == "lrgb":
        return [0, 1, 2] + [3 + i for i in RELIGHT_PTM_ORDER]
    return list(range(fit.basis.channels))


def plane_quantisation(fit: RtiFit) -> tuple[np.ndarray, np.ndarray]:
    """(scale, bias) per plane: v = coefficient / scale + bias in [0, 1] (the colour's: 1 and 0)."""
    order = plane_channels(fit)
    lo, hi = fit.lo[order], fit.hi[order]
    scale = np.maximum(hi - lo, 1e-6)
    bias = -lo / scale
    if fit.basis.colorspace == "lrgb":
        scale[:3], bias[:3] = 1.0, 0.0
    return scale, bias


def write_relight_web(fit: RtiFit, out: Path, *, fit_dir: Path | None = None, quality: int = 98,
                      tiles: bool = False, progress=None) -> Path:
    """`out`/info.json and plane_0..N.jpg (and normals.jpg from the fit folder's normals, encoded (n + 1) / 2),
    strip by strip; tiles: a Deep Zoom pyramid beside every image (plane_N.dzi, plane_N_files/)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    order = plane_channels(fit)
    scale, bias = plane_quantisation(fit)
    njpegs = (len(order) + 2) // 3
    jpeg = {"Compression": f"jpeg:{quality}", "jpeg:subsampling": "4:4:4"}
    specs = {f"plane_{i}": Image(f"plane_{i}.jpg", 3, jpeg) for i in range(njpegs)}
    if fit_dir is not None:
        specs["normals"] = Image("normals.jpg", 3, jpeg)
    maps = FitMaps(fit_dir, ("normals",)) if fit_dir is not None else None
    try:
        with StripImages(out, specs, fit.width, fit.height, tiles) as images:
            s32, b32 = scale.astype(np.float32), bias.astype(np.float32)
            for y0, y1, a in fit.strips():
                v = np.clip(a[..., order] / s32 + b32, 0, 1)
                rows = {f"plane_{i}": v[..., 3 * i:3 * i + 3] for i in range(njpegs)}
                if maps is not None:
                    rows["normals"] = np.clip((maps.read(y0, y1)["normals"] + 1) / 2, 0, 1)
                images.write(rows)
                if progress:
                    progress(y1, fit.height)
    finally:
        if maps is not None:
            maps.close()
    info = {"width": fit.width, "height": fit.height, "format": "jpg", "type": fit.basis.name,
            "colorspace": fit.basis.colorspace, "nplanes": len(order), "quality": quality,
            "materials": [{"scale": [round(float(x), 7) for x in scale], "bias": [round(float(x), 7) for x in bias]}],
            "lights": [round(float(x), 6) for x in fit.directions.ravel()]}
    atomic_write_bytes(out / "info.json", (json.dumps(info, indent=1) + "\n").encode())
    return out
