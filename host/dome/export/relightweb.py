"""relight's web format (what relight-cli builds and OpenLIME and the relight viewer open): `info.json` and
`plane_N.jpg`, here for the project's own LRGB PTM (ptm.py), with `normals.jpg` from the fit when there is one.

The layout (relight's src/rti.cpp, and its .ptm import in legacy_rti.cpp): type "ptm", colorspace "lrgb", nine
planes in three RGB JPEGs: plane 0 the colour (r, g, b), plane 1 the luminance terms (1, x, y), plane 2 (x^2, xy,
y^2), where x, y are the light direction's lx, ly. Each plane value v in [0, 1] (the byte / 255) stands for the
coefficient (v - bias) * scale, with one scale and bias per plane in info.json's `materials`; the colour's are 1
and 0. Relighting is L * rgb with L the terms' weighted sum. The JPEGs are top row first, as images are.

relight writes its planes as JPEGs in the RGB colour space; OpenImageIO writes YCbCr, whose transform mixes the
three coefficients of a plane and whose default 4:2:0 subsampling halves two of them: so the planes are written
4:4:4 at quality 98, which holds the relit image within about 41 dB of the fit (relight's own: 42)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import stack as st
from ..atomic import atomic_write_bytes
from .ptm import PTM

# Our coefficients a0..a5 are u^2, v^2, uv, u, v, 1 (ptm.ptm_terms); relight's lrgb planes after the colour hold
# 1, x, y, x^2, xy, y^2.
RELIGHT_ORDER = (5, 3, 4, 0, 2, 1)


def write_relight_web(ptm: PTM, out: Path, *, lights: np.ndarray | None = None, normals: np.ndarray | None = None,
                      quality: int = 98) -> Path:
    """`out`/info.json, plane_0..2.jpg (and normals.jpg from (H, W, 3) unit normals, encoded (n + 1) / 2);
    lights (K, 3): the directions the PTM was fitted from, recorded as relight records them."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    a = ptm.coefficients[..., list(RELIGHT_ORDER)]
    lo = a.reshape(-1, 6).min(axis=0).astype(np.float64)
    hi = a.reshape(-1, 6).max(axis=0).astype(np.float64)
    scale = np.maximum(hi - lo, 1e-6)
    bias = -lo / scale
    v = a / scale.astype(np.float32) + bias.astype(np.float32)
    jpeg = {"Compression": f"jpeg:{quality}", "jpeg:subsampling": "4:4:4"}
    st.write_image(out / "plane_0.jpg", np.clip(ptm.colour, 0, 1), "uint8", jpeg)
    st.write_image(out / "plane_1.jpg", v[..., 0:3], "uint8", jpeg)
    st.write_image(out / "plane_2.jpg", v[..., 3:6], "uint8", jpeg)
    if normals is not None:
        st.write_image(out / "normals.jpg", np.clip((np.nan_to_num(normals) + 1) / 2, 0, 1), "uint8", jpeg)
    H, W = a.shape[:2]
    info = {"width": W, "height": H, "format": "jpg", "type": "ptm", "colorspace": "lrgb", "nplanes": 9,
            "quality": quality,
            "materials": [{"scale": [1.0, 1.0, 1.0] + [round(float(x), 7) for x in scale],
                           "bias": [0.0, 0.0, 0.0] + [round(float(x), 7) for x in bias]}]}
    if lights is not None:
        info["lights"] = [round(float(x), 6) for x in np.asarray(lights, dtype=float).ravel()]
    atomic_write_bytes(out / "info.json", (json.dumps(info, indent=1) + "\n").encode())
    return out
